"""Deterministic controllers shared by training and the runtime.

The HL's rotation actions turn the robot in place with this controller in training and on the
robot alike, so the HL learns the rotation behaviour it will get on board.
"""

from __future__ import annotations

import math

import numpy as np

from pew_runtime.contract.observation import wrap_angle
from pew_runtime.contract.spec import Spec


def body_to_wheels(v: float | np.ndarray, w: float | np.ndarray, spec: Spec) -> np.ndarray:
    """Linear (m/s) and angular (rad/s) body velocity -> (..., 2) wheel speeds (left, right)."""
    r, half = spec.robot.wheel_radius, spec.robot.wheel_separation / 2
    if isinstance(v, float) and isinstance(w, float):
        # One robot (the rotation controller, every tick of every turning robot in the HL
        # env): the same operations in scalar maths, without numpy's per-call cost.
        return np.array(((v - w * half) / r, (v + w * half) / r))
    v, w = np.asarray(v, dtype=np.float64), np.asarray(w, dtype=np.float64)
    return np.stack([(v - w * half) / r, (v + w * half) / r], axis=-1)


def wheels_to_body(wheels: np.ndarray, spec: Spec) -> np.ndarray:
    """(..., 2) wheel speeds (left, right) -> (..., 2) body velocity (v m/s, w rad/s)."""
    wheels = np.asarray(wheels, dtype=np.float64)
    r, sep = spec.robot.wheel_radius, spec.robot.wheel_separation
    v = r * (wheels[..., 0] + wheels[..., 1]) / 2
    w = r * (wheels[..., 1] - wheels[..., 0]) / sep
    return np.stack([v, w], axis=-1)


def rotation_wheel_speeds(yaw_error: float, spec: Spec, gain: float = 2.5) -> np.ndarray:
    """In-place turn toward ``yaw_error`` (rad, CCW positive): proportional, saturated at half the
    robot's top turn rate, with a floor so the last few degrees do not crawl."""
    w_max = 0.5 * spec.robot.max_angular_speed
    w_min = 0.15 * spec.robot.max_angular_speed
    w = min(max(gain * float(yaw_error), -w_max), w_max)
    if 0 < abs(w) < w_min:
        w = math.copysign(w_min, w)
    return body_to_wheels(0.0, w, spec)


class RotationTask:
    """Turn in place by a relative angle; ``command`` is called once per control tick."""

    def __init__(self, start_yaw: float, relative: float, spec: Spec) -> None:
        self.target = float(wrap_angle(start_yaw + relative))
        self.relative = relative
        self.spec = spec
        # Track the signed angle still to turn, so a half turn (+-pi) goes the chosen way.
        self._remaining = float(relative)
        self._last_yaw = float(start_yaw)

    def command(self, yaw: float) -> tuple[np.ndarray, bool]:
        """Wheel speeds for this tick and whether the turn is done."""
        yaw = float(yaw)
        self._remaining -= wrap_angle(yaw - self._last_yaw)
        self._last_yaw = yaw
        if abs(self._remaining) <= self.spec.control.rotation_tolerance_rad:
            return np.zeros(2), True
        return rotation_wheel_speeds(self._remaining, self.spec), False

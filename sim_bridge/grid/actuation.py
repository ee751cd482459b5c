"""How commanded wheel speeds become motion in the grid env: ideal, or with the robot's dynamics.

The ideal robot moves along the exact arc of its commanded wheel speeds from the first instant.
A real one does not: motor and firmware acceleration limits make its body speed ramp up, its
wheels are not quite equal and its commands arrive late, and the bridge's pybullet robot too
takes part of a period to follow a step and coasts a little when the command drops to zero
(``python benchmarks/sim_gap.py``; docs/results.md, "The bridge's robot against the training
env"). A policy trained on the ideal robot brakes and turns too late on a slower one.
:class:`Actuation` models the difference for many robots at once:

* the body velocity ``(v, w)`` moves toward the commanded one at most ``accel_lin`` /
  ``accel_ang`` per second (a rate limit, which is the shape pybullet's step responses have);
* each wheel's command is scaled by a gain (unequal gains make a commanded straight line curve);
* a new command takes effect ``delay_s`` into the period (the previous one runs until then).

Parameters are drawn per robot and episode from :class:`ActuationConfig`'s ranges, so a policy
trained over ranges around the measured values is robust to what cannot be matched exactly.
The observation's wheel speeds are then the robot's actual ones at the end of the period, as
the runtime reads them from odometry. ``ActuationConfig()`` is the ideal robot, whose path is
the exact arc, bit for bit as without this model (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pew_runtime.contract.controllers import body_to_wheels, wheels_to_body
from pew_runtime.contract.spec import Spec

Range = tuple[float, float]


@dataclass(frozen=True)
class ActuationConfig:
    """Ranges drawn per robot and episode (uniform; ``(x, x)`` fixes a value)."""

    accel_lin: Range = (math.inf, math.inf)  # m/s^2, the body's forward acceleration limit
    accel_ang: Range = (math.inf, math.inf)  # rad/s^2, its turning acceleration limit
    wheel_gain: Range = (1.0, 1.0)  # actual / commanded wheel speed, each wheel on its own
    # A new command starts this far into the period, at the first substep boundary at or after it.
    delay_s: Range = (0.0, 0.0)
    substeps: int = 5  # integration steps per control period when not ideal

    def __post_init__(self) -> None:
        for name in ("accel_lin", "accel_ang", "wheel_gain", "delay_s"):
            lo, hi = getattr(self, name)
            if not (lo <= hi) or lo < 0 or math.isnan(lo) or math.isnan(hi):
                raise ValueError(f"actuation.{name} must be a range 0 <= lo <= hi, got {(lo, hi)}")
        if self.accel_lin[0] <= 0 or self.accel_ang[0] <= 0:
            raise ValueError("actuation acceleration limits must be > 0")
        if self.substeps < 1:
            raise ValueError(f"actuation.substeps must be >= 1, got {self.substeps}")

    @property
    def ideal(self) -> bool:
        return (
            math.isinf(self.accel_lin[0])
            and math.isinf(self.accel_ang[0])
            and self.wheel_gain == (1.0, 1.0)
            and self.delay_s == (0.0, 0.0)
        )

    def describe(self) -> str:
        if self.ideal:
            return "ideal actuation"
        parts = []
        for name, unit in (("accel_lin", "m/s^2"), ("accel_ang", "rad/s^2"), ("delay_s", "s")):
            lo, hi = getattr(self, name)
            parts.append(f"{name} {lo:g}-{hi:g} {unit}")
        lo, hi = self.wheel_gain
        return "actuation: " + ", ".join(parts) + f", wheel gain {lo:g}-{hi:g}"


# Ranges a policy is trained over to be robust (the `robust` presets). The bridge's pybullet
# robot measures 5.3 m/s^2 and 28 rad/s^2 (benchmarks/sim_gap.py on val-00; docs/results.md,
# "The bridge's robot against the training env"); a real base with firmware acceleration limits is
# slower, so the ranges reach down to 1.5 m/s^2 (0.33 s to full speed) and 6 rad/s^2.
ROBOT_RANGES = ActuationConfig(
    accel_lin=(1.5, 6.0),
    accel_ang=(6.0, 30.0),
    wheel_gain=(0.95, 1.05),
    delay_s=(0.0, 0.03),
)
# The named actuation models of the evaluations' --actuation options.
ACTUATIONS = {"ideal": ActuationConfig(), "robot": ROBOT_RANGES}


def named_actuation(name: str) -> ActuationConfig:
    """The actuation model ``name`` of ``ACTUATIONS``; ValueError naming the choices."""
    if name not in ACTUATIONS:
        raise ValueError(f"actuation must be one of {', '.join(ACTUATIONS)}, got {name!r}")
    return ACTUATIONS[name]


class Actuation:
    """Per-robot actuation state for ``n`` robots: drawn parameters and actual body velocity."""

    def __init__(self, cfg: ActuationConfig, n: int, spec: Spec, rng: np.random.Generator):
        self.cfg, self.spec, self.rng = cfg, spec, rng
        self.velocity = np.zeros((n, 2))  # actual (v, w) at the end of the last period
        self.actual = np.zeros((n, 2))  # the same as wheel speeds (rad/s): odometry's view
        self.previous = np.zeros((n, 2))  # the command of the last period (wheel rad/s)
        self.accel = np.full((n, 2), math.inf)
        self.gain = np.ones((n, 2))
        self.delay = np.zeros(n)
        self.reset(np.arange(n))

    def reset(self, idx: np.ndarray) -> None:
        """Robots ``idx`` stand still and draw this episode's parameters."""
        idx = np.asarray(idx, dtype=np.int64)
        self.velocity[idx] = 0.0
        self.actual[idx] = 0.0
        self.previous[idx] = 0.0
        if self.cfg.ideal or not len(idx):
            return
        c, k = self.cfg, len(idx)
        draw = self.rng.uniform
        self.accel[idx, 0] = draw(*c.accel_lin, k) if math.isfinite(c.accel_lin[1]) else math.inf
        self.accel[idx, 1] = draw(*c.accel_ang, k) if math.isfinite(c.accel_ang[1]) else math.inf
        self.gain[idx] = draw(*c.wheel_gain, (k, 2))
        self.delay[idx] = draw(*c.delay_s, k)

    def wheels(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), 2) actual wheel speeds (rad/s) at the end of the last period: what
        odometry reports and the LL observes."""
        return self.actual[idx]

    def move(self, backend, poses: np.ndarray, commands: np.ndarray, idx: np.ndarray, dt: float):
        """New poses of robots ``idx`` after one period of wheel ``commands``; updates their
        actual velocity. ``backend``: anything with ``step_diff_drive`` (the grid backend)."""
        limit = self.spec.robot.max_wheel_speed
        commands = np.clip(np.asarray(commands, dtype=np.float64), -limit, limit)
        if self.cfg.ideal:  # the ideal robot, exactly: the command is the motion
            self.actual[idx] = commands
            self.previous[idx] = commands
            return backend.step_diff_drive(poses, commands, dt)
        spec, h = self.spec, dt / self.cfg.substeps
        out = np.array(poses, dtype=np.float64, copy=True)
        vel = self.velocity[idx].copy()
        accel, gain, delay = self.accel[idx], self.gain[idx], self.delay[idx]
        previous = self.previous[idx] * gain
        current = commands * gain
        for s in range(self.cfg.substeps):
            target_wheels = np.where((s * h >= delay - 1e-9)[:, None], current, previous)
            vel = vel + np.clip(wheels_to_body(target_wheels, spec) - vel, -accel * h, accel * h)
            # a ramped (v, w) pair can ask a wheel for more than it has: clip, then say so in vel
            wheels = np.clip(body_to_wheels(vel[:, 0], vel[:, 1], spec), -limit, limit)
            vel = wheels_to_body(wheels, spec)
            out = backend.step_diff_drive(out, wheels, h)
        self.actual[idx] = wheels
        self.velocity[idx] = vel
        self.previous[idx] = commands
        return out

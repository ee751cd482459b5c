"""A mapless Dynamic Window Approach controller: the classical baseline a user would run instead.

Fox, Burgard & Thrun (1997), on the robot's own limits: every control period it samples wheel
speed pairs inside the *dynamic window* (reachable within one period under the wheel
acceleration limit, within the wheel speed limit), rolls each out as a constant-velocity arc
over a short horizon, drops arcs that come closer than a margin to a lidar point, and takes the
best score of

    heading   * (1 - |bearing of the goal from the arc's end pose| / pi)
  + progress  * (distance to the goal gained over the arc) / (top speed * horizon)
  + clearance * min(closest approach to a lidar point, clearance_cap) / clearance_cap
  + speed     * forward speed / top speed.

It reads exactly what the learned LL reads (the LL observation: min-pooled policy beams, the
goal in polar, the current wheel speeds), so the same function drives the in-process
evaluation and, with ``navigation.controller = "dwa"``, the onboard runtime, with no network
model. Defaults were tuned on the ``val`` worlds only (``docs/results.md``, "DWA"); the
parameters live in ``configs/dwa.toml`` too.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from pew_runtime.spec import Spec


@dataclass(frozen=True)
class DWAConfig:
    """DWA parameters. Accelerations are per wheel; times in seconds, distances in metres."""

    wheel_accel: float = 40.0  # rad/s^2 per wheel (0 -> top speed in ~0.36 s)
    wheel_samples: int = 7  # speeds sampled per wheel across the window (odd: keeps the centre)
    horizon_s: float = 1.6  # rollout length of each arc
    step_s: float = 0.2  # rollout resolution (0.1 m apart at top speed, below the margin+radius)
    margin: float = 0.04  # closest allowed approach of the body to a lidar point
    clearance_cap: float = 0.8  # clearance beyond this scores no more
    heading: float = 0.9
    progress: float = 1.0
    clearance: float = 0.5
    speed: float = 0.2
    sector_points: int = 3  # points per min-pooled sector (its edges and centre)

    def __post_init__(self) -> None:
        positive = ("wheel_accel", "horizon_s", "step_s", "clearance_cap")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"dwa.{name} must be a finite number > 0, got {v!r}")
        for name in ("margin", "heading", "progress", "clearance", "speed"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= 100):
                raise ValueError(f"dwa.{name} must be a number in 0..100, got {v!r}")
        for name, lo, hi in (("wheel_samples", 3, 41), ("sector_points", 1, 9)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"dwa.{name} must be an integer in {lo}..{hi}, got {v!r}")
        if self.step_s > self.horizon_s:
            raise ValueError("dwa.step_s must not exceed dwa.horizon_s")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DWAConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown dwa key(s) {', '.join(unknown)}; known: {', '.join(known)}")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class DWAController:
    """Wheel speeds (rad/s) from LL observations; stateless between calls (the current wheel
    speeds come in with the observation)."""

    def __init__(self, spec: Spec, cfg: DWAConfig | None = None) -> None:
        self.spec, self.cfg = spec, cfg or DWAConfig()
        lidar, robot = spec.lidar, spec.robot
        group = lidar.beams // lidar.policy_beams
        # Each min-pooled sector stands for points at its range across its whole arc.
        offsets = np.linspace(0.0, group - 1, self.cfg.sector_points)
        first = lidar.angle_min + np.arange(lidar.policy_beams) * group * lidar.angle_increment
        self._angles = (first[:, None] + offsets[None, :] * lidar.angle_increment).ravel()
        self._n_beams = lidar.policy_beams
        self._steps = max(1, round(self.cfg.horizon_s / self.cfg.step_s))
        self._r, self._sep = robot.wheel_radius, robot.wheel_separation
        self._v_top = robot.max_linear_speed

    def _obstacles(self, beams: np.ndarray) -> np.ndarray:
        """(k, 2) lidar points in the robot frame; sectors with no return dropped."""
        ranges = np.repeat(np.asarray(beams, np.float64), self.cfg.sector_points)
        ranges = ranges * self.spec.lidar.range_max
        keep = np.isfinite(ranges) & (ranges < 0.999 * self.spec.lidar.range_max)
        r, a = ranges[keep], self._angles[keep]
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)

    def wheels(self, obs: np.ndarray) -> np.ndarray:
        """(..., ll_obs_dim) observations -> (..., 2) wheel speeds in rad/s."""
        obs = np.asarray(obs, dtype=np.float64)
        flat = obs.reshape(-1, obs.shape[-1])
        out = np.array([self._one(row) for row in flat])
        return out.reshape(*obs.shape[:-1], 2)

    def _one(self, row: np.ndarray) -> tuple[float, float]:
        cfg, spec = self.cfg, self.spec
        nb = self._n_beams
        beams, (dist, bearing), current = row[:nb], row[nb : nb + 2], row[nb + 2 : nb + 4]
        top = spec.robot.max_wheel_speed
        reach = cfg.wheel_accel * spec.control.ll_period_s
        if not (math.isfinite(dist) and math.isfinite(bearing)):
            return 0.0, 0.0
        current = np.nan_to_num(current, nan=0.0, posinf=top, neginf=-top)
        options = [
            np.linspace(max(-top, c - reach), min(top, c + reach), cfg.wheel_samples)
            for c in np.clip(current, -top, top)
        ]
        wl, wr = (g.ravel() for g in np.meshgrid(*options, indexing="ij"))
        v = self._r * (wl + wr) / 2.0
        w = self._r * (wr - wl) / self._sep
        # Constant-velocity arcs, sampled every step_s (exact integration of the unicycle).
        t = cfg.step_s * np.arange(1, self._steps + 1)
        theta = w[:, None] * t[None, :]
        small = np.abs(w) < 1e-6
        w_safe = np.where(small, 1.0, w)[:, None]
        x = np.where(small[:, None], v[:, None] * t, v[:, None] * np.sin(theta) / w_safe)
        y = np.where(small[:, None], 0.0, v[:, None] * (1.0 - np.cos(theta)) / w_safe)
        pts = self._obstacles(beams)
        # Only points an arc can come near matter (the rest cannot change any arc's score).
        reach_m = self._v_top * cfg.horizon_s + spec.robot.body_radius + cfg.clearance_cap
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < reach_m].astype(np.float32)
        if len(pts):
            px, py = x.astype(np.float32), y.astype(np.float32)
            dx = px[:, :, None] - pts[None, None, :, 0]
            dy = py[:, :, None] - pts[None, None, :, 1]
            nearest = (dx * dx + dy * dy).min(axis=(1, 2))
            approach = np.sqrt(nearest.astype(np.float64)) - spec.robot.body_radius
        else:
            approach = np.full(len(v), np.inf)
        goal = np.array([dist * math.cos(bearing), dist * math.sin(bearing)])
        # Stop where the goal is: an arc that passes the goal is scored at its closest point.
        gd = np.hypot(goal[0] - x, goal[1] - y)
        end = gd.argmin(axis=1)
        rows = np.arange(len(v))
        ex, ey, eth = x[rows, end], y[rows, end], theta[rows, end]
        to_goal = np.arctan2(goal[1] - ey, goal[0] - ex) - eth
        to_goal = np.abs((to_goal + np.pi) % (2 * np.pi) - np.pi)
        at_goal = gd[rows, end] < spec.control.goal_radius
        heading = np.where(at_goal, 1.0, 1.0 - to_goal / np.pi)
        progress = (dist - gd[rows, end]) / (self._v_top * cfg.horizon_s)
        clear = np.minimum(approach, cfg.clearance_cap) / cfg.clearance_cap
        score = (
            cfg.heading * heading
            + cfg.progress * progress
            + cfg.clearance * clear
            + cfg.speed * np.maximum(v, 0.0) / self._v_top
        )
        # Admissible: clear of every point, and able to stop before the closest one.
        braking = np.maximum(v, 0.0) ** 2 / (2.0 * self._r * cfg.wheel_accel)
        ok = (approach > cfg.margin) & (approach - braking > 0.0)
        if not ok.any():
            # Boxed in: turn in place toward the side with more room, at the window's edge.
            n = len(beams)
            left = float(np.sum(beams[n // 2 :]))
            right = float(np.sum(beams[: n // 2]))
            spin = min(top, abs(float(current[1] - current[0])) / 2 + reach)
            return (-spin, spin) if left >= right else (spin, -spin)
        score = np.where(ok, score, -np.inf)
        best = int(score.argmax())
        return float(wl[best]), float(wr[best])

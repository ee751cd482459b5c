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
from typing import Any, NamedTuple

import numpy as np

from pew_runtime.contract.spec import Spec


@dataclass(frozen=True)
class DWAConfig:
    """DWA parameters. Accelerations are per wheel; times in seconds, distances in metres."""

    wheel_accel: float = 40.0  # rad/s^2 per wheel (0 -> top speed in ~0.36 s)
    wheel_samples: int = 7  # speeds sampled per wheel across the window (odd: keeps the centre)
    horizon_s: float = 1.6  # rollout length of each arc
    step_s: float = 0.2  # rollout resolution (0.1 m apart at top speed, below the margin+radius)
    margin: float = 0.04  # closest allowed approach of the body to a lidar point
    clearance_cap: float = 0.8  # clearance beyond this scores no more
    # Weights tuned on the val suite (configs/dwa.toml has the candidates and their figures).
    heading: float = 0.2
    progress: float = 2.0
    clearance: float = 0.5
    speed: float = 0.5
    sector_points: int = 3  # points per min-pooled sector (its edges and centre)

    def __post_init__(self) -> None:
        positive = ("wheel_accel", "horizon_s", "step_s", "clearance_cap")
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not (
                isinstance(v, int | float) and math.isfinite(v) and v > 0
            ):
                raise ValueError(f"dwa.{name} must be a finite number > 0, got {v!r}")
        for name in ("margin", "heading", "progress", "clearance", "speed"):
            v = getattr(self, name)
            bad = isinstance(v, bool) or not isinstance(v, int | float)
            if bad or not (math.isfinite(v) and 0 <= v <= 100):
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


class DWAModel:
    """The controller behind the runtime's model interface for the ``ll`` role: ``run(obs=...)``
    gives ``{"wheel_speeds": (1, 2)}`` in rad/s, as the exported LL network does."""

    def __init__(self, spec: Spec, cfg: DWAConfig | None = None) -> None:
        self.controller = DWAController(spec, cfg)
        self.path = _Named("dwa (pew_runtime.contract.dwa)")

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        return {"wheel_speeds": self.controller.wheels(inputs["obs"]).astype(np.float32)}


class ShieldedModel:
    """An LL model whose wheel commands pass DWA's admissibility check against the scan in the
    same observation (``navigation.shield = true``): the robot's safety layer under the learned
    policy. Everything but ``run`` is the wrapped model's."""

    def __init__(self, model: Any, spec: Spec, cfg: DWAConfig | None = None) -> None:
        self.model = model
        self.controller = DWAController(spec, cfg)

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        out = dict(self.model.run(**inputs))
        obs, proposed = np.asarray(inputs["obs"]), np.asarray(out["wheel_speeds"])
        ctrl = self.controller
        # Batch 1, the robot's case: a command the check admits goes out as the model gave it.
        if np.ndim(obs) == 2 and np.shape(obs)[0] == 1 and np.shape(proposed) == (1, 2):
            if ctrl.admits(obs[0, : ctrl.spec.lidar.policy_beams], *proposed[0]):
                out["wheel_speeds"] = np.asarray(proposed, dtype=np.float32)
            else:
                rows = np.asarray(obs, dtype=np.float64)
                fixed = ctrl._replace(rows, np.asarray(proposed, dtype=np.float64))
                out["wheel_speeds"] = fixed.astype(np.float32)
            return out
        out["wheel_speeds"] = ctrl.shield(obs, proposed).astype(np.float32)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.model, name)


class _Arcs(NamedTuple):
    """Every candidate's arc (R, C[, T]) and whether DWA admits it."""

    v: np.ndarray  # forward speed, m/s
    x: np.ndarray  # arc samples in the robot frame
    y: np.ndarray
    theta: np.ndarray
    approach: np.ndarray  # closest approach of the body to a lidar point, m
    ok: np.ndarray  # clear by the margin and able to brake before the closest point


@dataclass(frozen=True)
class _Named:
    """Stands in for a model file's path where the runtime prints one (``path.name``)."""

    name: str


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
        self._cos, self._sin = np.cos(self._angles)[None, :], np.sin(self._angles)[None, :]
        # The same directions as (2, sectors, points per sector): one scan's points in one
        # broadcast product (the one-row paths below).
        self._trig = np.stack([np.cos(self._angles), np.sin(self._angles)]).reshape(
            2, lidar.policy_beams, self.cfg.sector_points
        )
        self._n_beams = lidar.policy_beams
        self._steps = max(1, round(self.cfg.horizon_s / self.cfg.step_s))
        self._t = self.cfg.step_s * np.arange(1, self._steps + 1)
        self._r, self._sep = robot.wheel_radius, robot.wheel_separation
        self._v_top = robot.max_linear_speed
        self._body = robot.body_radius
        self._rmax = lidar.range_max
        self._near = 0.999 * lidar.range_max
        self._brake = 2.0 * robot.wheel_radius * self.cfg.wheel_accel
        u = np.linspace(0.0, 1.0, self.cfg.wheel_samples)  # _window's, as tables per wheel
        self._u_left = np.repeat(u, self.cfg.wheel_samples)
        self._u_right = np.tile(u, self.cfg.wheel_samples)
        # A point farther than this from the robot is farther from every sample of every arc
        # (the last at t[-1], which rounding can put past horizon_s) than any rule below looks
        # (the margin, the braking distance at top speed, the clearance cap), so dropping it
        # changes no verdict (a centimetre spare for float32).
        self._reach_m = (
            self._v_top * self._t[-1]
            + robot.body_radius
            + max(self.cfg.clearance_cap, self.cfg.margin, self._v_top**2 / self._brake)
            + 0.01
        )

    def _obstacles(self, beams: np.ndarray) -> np.ndarray:
        """(R, k, 2) lidar points in the robot frame per row; sectors with no return are put
        far away (they can never be the nearest point of an arc that matters)."""
        rmax = self.spec.lidar.range_max
        ranges = np.repeat(np.asarray(beams, np.float64), self.cfg.sector_points, axis=-1) * rmax
        ranges = np.where(np.isfinite(ranges) & (ranges < 0.999 * rmax), ranges, _FAR_M)
        return np.stack([ranges * self._cos, ranges * self._sin], axis=-1).astype(np.float32)

    def wheels(self, obs: np.ndarray) -> np.ndarray:
        """(..., ll_obs_dim) observations -> (..., 2) wheel speeds in rad/s; every row in one
        vectorised pass (the evaluation drives 16 robots at once)."""
        obs = np.asarray(obs, dtype=np.float64)
        flat = obs.reshape(-1, obs.shape[-1])
        return self._batch(flat).reshape(*obs.shape[:-1], 2)

    def _current(self, rows: np.ndarray) -> np.ndarray:
        """(R, 2) wheel speeds from LL observation rows, NaN as 0, clipped to the top speed."""
        nb, top = self._n_beams, self.spec.robot.max_wheel_speed
        return np.clip(np.nan_to_num(rows[:, nb + 2 : nb + 4], nan=0.0), -top, top)

    def _window(self, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R, 2) current wheel speeds -> (R, S*S) left and right wheel speed candidates: the
        dynamic window per wheel, sampled evenly."""
        cfg, top = self.cfg, self.spec.robot.max_wheel_speed
        reach = cfg.wheel_accel * self.spec.control.ll_period_s
        u = np.linspace(0.0, 1.0, cfg.wheel_samples)
        lo, hi = np.maximum(-top, current - reach), np.minimum(top, current + reach)
        opts = lo[:, :, None] + (hi - lo)[:, :, None] * u  # (R, 2, S)
        wl = np.repeat(opts[:, 0], cfg.wheel_samples, axis=1)
        wr = np.tile(opts[:, 1], (1, cfg.wheel_samples))
        return wl, wr

    def _arcs(self, beams: np.ndarray, wl: np.ndarray, wr: np.ndarray) -> _Arcs:
        """Roll every (R, C) wheel speed candidate out as a constant-velocity arc and measure
        its closest approach to the row's lidar points."""
        spec = self.spec
        v, x, y, theta = self._rollout(wl, wr)  # arcs (R, C, T)
        pts = self._obstacles(beams)  # (R, K, 2)
        # Only points an arc can come near matter: keep each row's nearest ones up to the
        # largest count any row has within reach (rectangular arrays, a third of the work).
        r2 = (pts * pts).sum(axis=2)
        keep = max(1, int((r2 < self._reach_m * self._reach_m).sum(axis=1).max()))
        order = np.argsort(r2, axis=1)[:, :keep]
        pts = np.take_along_axis(pts, order[..., None], axis=1)
        px, py = x.astype(np.float32)[..., None], y.astype(np.float32)[..., None]
        dx = px - pts[:, None, None, :, 0]
        dy = py - pts[:, None, None, :, 1]
        nearest = (dx * dx + dy * dy).min(axis=(2, 3)).astype(np.float64)  # (R, C)
        approach = np.sqrt(nearest) - spec.robot.body_radius
        return _Arcs(v, x, y, theta, approach, self._admits(v, approach))

    def _rollout(self, wl: np.ndarray, wr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Forward speed (...) and the constant-velocity arcs x, y, theta (..., T) of wheel
        speeds (...), sampled every step_s (exact integration of the unicycle)."""
        v = self._r * (wl + wr) / 2.0
        w = self._r * (wr - wl) / self._sep
        t = self.cfg.step_s * np.arange(1, self._steps + 1)
        theta = w[..., None] * t
        small = np.abs(w) < 1e-6
        w_safe = np.where(small, 1.0, w)[..., None]
        x = np.where(small[..., None], v[..., None] * t, v[..., None] * np.sin(theta) / w_safe)
        y = np.where(small[..., None], 0.0, v[..., None] * (1.0 - np.cos(theta)) / w_safe)
        return v, x, y, theta

    def _admits(self, v: np.ndarray, approach: np.ndarray) -> np.ndarray:
        """Admissible: clear of every point by the margin, and able to stop before the
        closest one."""
        braking = np.maximum(v, 0.0) ** 2 / (2.0 * self._r * self.cfg.wheel_accel)
        return (approach > self.cfg.margin) & (approach - braking > 0.0)

    def shield(self, obs: np.ndarray, wheels: np.ndarray) -> np.ndarray:
        """Another controller's wheel commands (rad/s), kept where DWA would admit them.

        (..., ll_obs_dim) observations and (..., 2) proposed wheel speeds. A proposal whose
        constant-velocity arc comes within ``margin`` of a lidar point, or cannot brake before
        it, is replaced by the admissible dynamic-window candidate nearest to it in wheel
        speeds; with none admissible, by DWA's turn in place toward the open side. The
        learned LL keeps every decision the scan does not forbid.
        """
        obs = np.asarray(obs, dtype=np.float64)
        rows = obs.reshape(-1, obs.shape[-1])
        prop = np.asarray(wheels, dtype=np.float64).reshape(-1, 2)
        nb = self._n_beams
        out = prop.copy()
        # Most commands pass: judge each proposal's own arc first, and roll the whole window out
        # only for the rows it fails (a point beyond an arc's reach never changes whether the
        # arc is admissible, so this gives what judging everything at once gives).
        if len(rows) == 1:
            if not self.admits(rows[0, :nb], prop[0, 0], prop[0, 1]):
                out = self._replace(rows, prop)
            return out.reshape(np.shape(wheels))
        bad = ~self._admissible(rows[:, :nb], prop[:, 0], prop[:, 1])
        if bad.any():
            out[bad] = self._replace(rows[bad], prop[bad])
        return out.reshape(np.shape(wheels))

    def _replace(self, rows: np.ndarray, prop: np.ndarray) -> np.ndarray:
        """(R, 2) replacements for refused proposals (R, 2) on float64 observation rows: the
        admissible window candidate nearest in wheel speeds, else the turn in place."""
        if len(rows) == 1:
            return self._replace_one(rows[0], float(prop[0, 0]), float(prop[0, 1]))[None]
        nb = self._n_beams
        current = self._current(rows)
        wl, wr = self._window(current)
        ok = self._arcs(rows[:, :nb], wl, wr).ok
        gap = (wl - prop[:, :1]) ** 2 + (wr - prop[:, 1:]) ** 2
        best = np.where(ok, gap, np.inf).argmin(axis=1)
        idx = np.arange(len(rows))
        fixed = np.stack([wl[idx, best], wr[idx, best]], axis=1)
        stuck = ~ok.any(axis=1)
        if stuck.any():
            fixed[stuck] = self._turn_away(rows[:, :nb], current)[stuck]
        return fixed

    def _admissible(self, beams: np.ndarray, wl: np.ndarray, wr: np.ndarray) -> np.ndarray:
        """(R,) whether each row's one command (wl, wr) passes :meth:`_arcs`' rule, by the
        same rollout and rule without its bookkeeping for many candidates (the batched
        shield; one row goes to :meth:`admits`)."""
        v, x, y, _ = self._rollout(wl, wr)  # arcs (R, T)
        pts = self._obstacles(beams)  # every point: those out of reach cannot be the nearest
        dx = x.astype(np.float32)[:, :, None] - pts[:, None, :, 0]
        dy = y.astype(np.float32)[:, :, None] - pts[:, None, :, 1]
        nearest = (dx * dx + dy * dy).min(axis=(1, 2)).astype(np.float64)
        return self._admits(v, np.sqrt(nearest) - self.spec.robot.body_radius)

    def admits(self, beams: np.ndarray, wl: float, wr: float) -> bool:
        """Whether DWA admits the one command (wl, wr) rad/s against one row of policy beams
        (nb,): :meth:`_arcs`' rule for a single arc, the shield's check on every LL tick.

        The same arithmetic as the batched rule, step for step (float64 rollout and braking,
        float32 points and squared distances), in about twenty numpy calls on arrays of at most
        a couple of thousand elements and Python floats for the scalars: at batch 1 a numpy
        call costs far more than its arithmetic, so the count of calls is the cost. The
        sectors' directions and the rollout's sample times are tables built once.
        """
        wl, wr = float(wl), float(wr)
        _, pts = self._points(beams)
        pts = pts.reshape(2, -1)
        v = self._r * (wl + wr) / 2.0
        w = self._r * (wr - wl) / self._sep
        arc = np.empty((2, self._steps))  # x, y at each step of the constant-velocity arc
        if abs(w) < 1e-6:
            np.multiply(v, self._t, out=arc[0])
            arc[1] = 0.0
        else:
            theta = w * self._t
            np.sin(theta, out=arc[0])
            np.cos(theta, out=arc[1])
            np.subtract(1.0, arc[1], out=arc[1])
            arc *= v
            arc /= w
        d = arc.astype(np.float32)[:, :, None] - pts[:, None, :]  # (2, T, K)
        d *= d
        approach = math.sqrt(float((d[0] + d[1]).min())) - self._body
        ahead = max(v, 0.0)
        return approach > self.cfg.margin and approach - ahead * ahead / self._brake > 0.0

    def _points(self, beams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One row of policy beams (nb,) -> each sector's range (nb,) float64 and its points
        (2, nb, sector_points) float32, x and y in the robot frame: :meth:`_obstacles` for
        one row."""
        r = np.multiply(beams, self._rmax, dtype=np.float64)
        r = np.where(np.isfinite(r) & (r < self._near), r, _FAR_M)
        return r, (r[:, None] * self._trig).astype(np.float32)

    def _replace_one(self, row: np.ndarray, pl: float, pr: float) -> np.ndarray:
        """:meth:`_replace` for one float64 observation row and its refused proposal
        (pl, pr), as (2,) wheel speeds: the same window, rule and choice with the batched
        path's arithmetic, in fewer numpy calls (the window from tables, the arcs written
        into one array) and only the points that can come near some arc."""
        nb, top, cfg = self._n_beams, self.spec.robot.max_wheel_speed, self.cfg
        reach = cfg.wheel_accel * self.spec.control.ll_period_s
        current, window = [], []
        for c, u in ((float(row[nb + 2]), self._u_left), (float(row[nb + 3]), self._u_right)):
            c = 0.0 if math.isnan(c) else min(max(c, -top), top)  # _current's rule
            lo, hi = max(-top, c - reach), min(top, c + reach)
            current.append(c)
            window.append(lo + (hi - lo) * u)  # _window's candidates, left i * S + right j
        wl, wr = window
        v = self._r * (wl + wr) / 2.0
        w = self._r * (wr - wl) / self._sep
        small = np.abs(w) < 1e-6
        straight = small.any()
        arc = np.empty((2, len(wl), self._steps))  # _rollout's x, y (C, T)
        theta = w[:, None] * self._t
        np.sin(theta, out=arc[0])
        np.cos(theta, out=arc[1])
        np.subtract(1.0, arc[1], out=arc[1])
        arc *= v[:, None]
        arc /= np.where(small, 1.0, w)[:, None] if straight else w[:, None]
        if straight:
            arc[0, small] = v[small, None] * self._t
            arc[1, small] = 0.0
        arc = arc.astype(np.float32).reshape(2, 1, -1)  # (2, 1, C*T)
        # A point farther from every sample of every arc than the body, the margin and the
        # largest braking distance decides nothing: only points inside the samples' bounding
        # box grown by that much go into the distances (a centimetre spare for float32).
        grow = self._body + max(cfg.margin, max(float(v.max()), 0.0) ** 2 / self._brake) + 0.01
        _, pts = self._points(row[:nb])
        pts = pts.reshape(2, -1, 1)  # (2, K, 1)
        inside = (pts > arc.min(axis=2, keepdims=True) - grow).all(axis=0)
        inside &= (pts < arc.max(axis=2, keepdims=True) + grow).all(axis=0)
        inside = inside[:, 0]
        if inside.any():
            d = arc - pts[:, inside]  # (2, k, C*T): the long axis innermost
            d *= d
            nearest = (d[0] + d[1]).min(axis=0).reshape(len(wl), -1).min(axis=1)
            ok = self._admits(v, np.sqrt(nearest.astype(np.float64)) - self._body)
        else:  # nothing near any arc
            ok = np.ones(len(wl), dtype=bool)
        if not ok.any():
            return self._turn_away(row[None, :nb], np.array([current]))[0]
        gap = (wl - pl) ** 2 + (wr - pr) ** 2
        best = int(np.where(ok, gap, np.inf).argmin())
        return np.array([wl[best], wr[best]])

    def _turn_away(self, beams: np.ndarray, current: np.ndarray) -> np.ndarray:
        """Boxed in: turn in place toward the side with more room, at the window's edge."""
        nb, top = self._n_beams, self.spec.robot.max_wheel_speed
        reach = self.cfg.wheel_accel * self.spec.control.ll_period_s
        half = nb // 2
        left = beams[:, half:].sum(axis=1) >= beams[:, :half].sum(axis=1)
        spin = np.minimum(top, np.abs(current[:, 1] - current[:, 0]) / 2 + reach)
        return np.stack([np.where(left, -spin, spin), np.where(left, spin, -spin)], axis=1)

    def _batch(self, rows: np.ndarray) -> np.ndarray:
        cfg, spec = self.cfg, self.spec
        nb = self._n_beams
        beams, dist, bearing = rows[:, :nb], rows[:, nb], rows[:, nb + 1]
        current = self._current(rows)
        wl, wr = self._window(current)
        v, x, y, theta, approach, ok = self._arcs(beams, wl, wr)
        gx, gy = dist * np.cos(bearing), dist * np.sin(bearing)
        # Stop where the goal is: an arc that passes the goal is scored at its closest point.
        gd = np.hypot(gx[:, None, None] - x, gy[:, None, None] - y)
        end = gd.argmin(axis=2)[..., None]
        ex, ey = np.take_along_axis(x, end, 2)[..., 0], np.take_along_axis(y, end, 2)[..., 0]
        eth = np.take_along_axis(theta, end, 2)[..., 0]
        egd = np.take_along_axis(gd, end, 2)[..., 0]
        to_goal = np.arctan2(gy[:, None] - ey, gx[:, None] - ex) - eth
        to_goal = np.abs((to_goal + np.pi) % (2 * np.pi) - np.pi)
        heading = np.where(egd < spec.control.goal_radius, 1.0, 1.0 - to_goal / np.pi)
        progress = (dist[:, None] - egd) / (self._v_top * cfg.horizon_s)
        clear = np.minimum(approach, cfg.clearance_cap) / cfg.clearance_cap
        score = (
            cfg.heading * heading
            + cfg.progress * progress
            + cfg.clearance * clear
            + cfg.speed * np.maximum(v, 0.0) / self._v_top
        )
        best = np.where(ok, score, -np.inf).argmax(axis=1)
        rows_idx = np.arange(len(rows))
        out = np.stack([wl[rows_idx, best], wr[rows_idx, best]], axis=1)
        stuck = ~ok.any(axis=1)
        if stuck.any():
            out[stuck] = self._turn_away(beams, current)[stuck]
        # No goal to head for (non-finite polar): stand still.
        out[~(np.isfinite(dist) & np.isfinite(bearing))] = 0.0
        return out


_FAR_M = 1e3  # where a sector without a return is put

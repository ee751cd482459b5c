"""The safety layer's reference: a plain implementation of DWA's admissibility check and its
fallback, and the recorded (observation, command) pairs the fast one is held to.

``ReferenceShield`` is the straightforward rule, one numpy expression per step and every row
and candidate at once: roll the command out as a constant-velocity arc, put the min-pooled
sectors' points in the robot frame, take the closest approach, admit by margin and braking
distance; a refused command is replaced by the admissible dynamic-window candidate nearest to
it, or, with none, by a turn in place toward the open side. ``DWAController.shield`` must
decide exactly as it does (``tests/test_shield.py``).

The pairs (``fixtures/shield_pairs.npz``) come from project code: grid-lidar scans of named
worlds at seeded poses, many close to a wall, turned into LL observations with seeded
subgoals and wheel speeds; each observation carries the shipped LL's command for it
(``models/ll.onnx``) and a seeded sweep over the wheel range with its edge cases (full speed
ahead, straight lines, spins in place, standing still, the current speeds). Regenerate with
``PYTHONPATH=. python tests/shield_reference.py`` from the repository root (needs the
simulator's numba; the same seed gives the same file); the test reads the file only, so it
runs on the runtime's base install.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pew_runtime.contract.dwa import DWAConfig
from pew_runtime.contract.spec import Spec

PAIRS = Path(__file__).resolve().parent / "fixtures" / "shield_pairs.npz"
FAR_M = 1e3  # where a sector without a return is put


class ReferenceShield:
    """DWA's admissibility rule and the shield's fallback, for (R, ll_obs_dim) observation
    rows and (R, C) wheel speed candidates in rad/s."""

    def __init__(self, spec: Spec, cfg: DWAConfig | None = None) -> None:
        self.spec, self.cfg = spec, cfg or DWAConfig()
        lidar = spec.lidar
        group = lidar.beams // lidar.policy_beams
        offsets = np.linspace(0.0, group - 1, self.cfg.sector_points)
        first = lidar.angle_min + np.arange(lidar.policy_beams) * group * lidar.angle_increment
        angles = (first[:, None] + offsets[None, :] * lidar.angle_increment).ravel()
        self.cos, self.sin = np.cos(angles)[None, :], np.sin(angles)[None, :]
        self.nb = lidar.policy_beams
        self.steps = max(1, round(self.cfg.horizon_s / self.cfg.step_s))

    def obstacles(self, beams: np.ndarray) -> np.ndarray:
        """(R, K, 2) float32 points: each sector's range at its edges and centre."""
        rmax = self.spec.lidar.range_max
        ranges = np.repeat(np.asarray(beams, np.float64), self.cfg.sector_points, axis=-1) * rmax
        ranges = np.where(np.isfinite(ranges) & (ranges < 0.999 * rmax), ranges, FAR_M)
        return np.stack([ranges * self.cos, ranges * self.sin], axis=-1).astype(np.float32)

    def rollout(self, wl: np.ndarray, wr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Forward speed (...) and the arc x, y (..., T): the unicycle, integrated exactly."""
        robot = self.spec.robot
        v = robot.wheel_radius * (wl + wr) / 2.0
        w = robot.wheel_radius * (wr - wl) / robot.wheel_separation
        t = self.cfg.step_s * np.arange(1, self.steps + 1)
        theta = w[..., None] * t
        small = np.abs(w) < 1e-6
        w_safe = np.where(small, 1.0, w)[..., None]
        x = np.where(small[..., None], v[..., None] * t, v[..., None] * np.sin(theta) / w_safe)
        y = np.where(small[..., None], 0.0, v[..., None] * (1.0 - np.cos(theta)) / w_safe)
        return v, x, y

    def admissible(self, beams: np.ndarray, wl: np.ndarray, wr: np.ndarray) -> np.ndarray:
        """(R, C) bool for (R, nb) beams and (R, C) candidates: clear of every point by the
        margin, and able to brake before the closest one."""
        robot = self.spec.robot
        v, x, y = self.rollout(wl, wr)  # (R, C, T)
        pts = self.obstacles(beams)  # (R, K, 2)
        dx = x.astype(np.float32)[..., None] - pts[:, None, None, :, 0]
        dy = y.astype(np.float32)[..., None] - pts[:, None, None, :, 1]
        nearest = (dx * dx + dy * dy).min(axis=(2, 3)).astype(np.float64)
        approach = np.sqrt(nearest) - robot.body_radius
        braking = np.maximum(v, 0.0) ** 2 / (2.0 * robot.wheel_radius * self.cfg.wheel_accel)
        return (approach > self.cfg.margin) & (approach - braking > 0.0)

    def window(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Current wheel speeds (R, 2) and the (R, S*S) left and right candidates around them."""
        nb, top = self.nb, self.spec.robot.max_wheel_speed
        current = np.clip(np.nan_to_num(rows[:, nb + 2 : nb + 4], nan=0.0), -top, top)
        reach = self.cfg.wheel_accel * self.spec.control.ll_period_s
        u = np.linspace(0.0, 1.0, self.cfg.wheel_samples)
        lo, hi = np.maximum(-top, current - reach), np.minimum(top, current + reach)
        opts = lo[:, :, None] + (hi - lo)[:, :, None] * u
        wl = np.repeat(opts[:, 0], self.cfg.wheel_samples, axis=1)
        wr = np.tile(opts[:, 1], (1, self.cfg.wheel_samples))
        return current, wl, wr

    def turn_away(self, beams: np.ndarray, current: np.ndarray) -> np.ndarray:
        """Boxed in: a turn in place toward the side with more room, at the window's edge."""
        top = self.spec.robot.max_wheel_speed
        reach = self.cfg.wheel_accel * self.spec.control.ll_period_s
        half = self.nb // 2
        left = beams[:, half:].sum(axis=1) >= beams[:, :half].sum(axis=1)
        spin = np.minimum(top, np.abs(current[:, 1] - current[:, 0]) / 2 + reach)
        return np.stack([np.where(left, -spin, spin), np.where(left, spin, -spin)], axis=1)

    def decide(self, rows: np.ndarray, prop: np.ndarray) -> dict[str, np.ndarray]:
        """Per row: ``kept`` (the proposal is admissible), ``choice`` (the window candidate
        index taken, -1 where kept or boxed in), ``stuck`` (no candidate admissible) and
        ``wheels`` (the command the shield gives)."""
        rows = np.asarray(rows, np.float64)
        prop = np.asarray(prop, np.float64)
        beams = rows[:, : self.nb]
        kept = self.admissible(beams, prop[:, :1], prop[:, 1:])[:, 0]
        current, wl, wr = self.window(rows)
        ok = self.admissible(beams, wl, wr)
        gap = (wl - prop[:, :1]) ** 2 + (wr - prop[:, 1:]) ** 2
        best = np.where(ok, gap, np.inf).argmin(axis=1)
        idx = np.arange(len(rows))
        fixed = np.stack([wl[idx, best], wr[idx, best]], axis=1)
        stuck = ~ok.any(axis=1)
        fixed[stuck] = self.turn_away(beams, current)[stuck]
        choice = np.where(kept | stuck, -1, best)
        wheels = np.where(kept[:, None], prop, fixed)
        return {"kept": kept, "choice": choice, "stuck": stuck & ~kept, "wheels": wheels}


def make_pairs(spec: Spec, seed: int = 0) -> dict[str, np.ndarray]:
    """``obs`` (N, ll_obs_dim) float32 and ``commands`` (N, M, 2) float32 rad/s (see the
    module docstring); deterministic in ``seed``."""
    from pew_runtime.contract.models import load_model
    from pew_runtime.contract.observation import ll_observation
    from sim_bridge.grid.fast_backend import GridWorldBackend
    from sim_bridge.worlds.catalog import load_world

    rng = np.random.default_rng(seed)
    top = spec.robot.max_wheel_speed
    obs_parts = []
    for name in ("test-a", "test-b", "val-00", "val-scan-00"):
        world = load_world(name)
        backend = GridWorldBackend.from_world(world, spec, threads=1)
        width, height = world.size_m
        cand = np.column_stack(
            [
                rng.uniform(0, width, 4000),
                rng.uniform(0, height, 4000),
                rng.uniform(-np.pi, np.pi, 4000),
            ]
        )
        free = cand[~backend.collides(cand[:, :2], margin=0.005)]
        # Most poses close to something (where the check decides), some in the open.
        tight = free[backend.collides(free[:, :2], margin=0.08)][:20]
        near = free[backend.collides(free[:, :2], margin=0.35)][20:45]
        open_ = free[~backend.collides(free[:, :2], margin=0.35)][:15]
        poses = np.concatenate([tight, near, open_])
        scans = backend.cast(poses)
        n = len(poses)
        polar = np.stack([rng.uniform(0.3, 2.0, n), rng.uniform(-np.pi, np.pi, n)], axis=1)
        current = rng.uniform(-1, 1, (n, 2)) * top
        current[: n // 4] = top * rng.uniform(0.6, 1.0, (n // 4, 1))  # driving ahead
        obs_parts.append(ll_observation(scans, polar, current, spec))
    obs = np.concatenate(obs_parts).astype(np.float32)
    n, nb = len(obs), spec.lidar.policy_beams
    ll = load_model(Path(__file__).resolve().parents[1] / "models" / "ll.onnx", "ll", spec)
    learned = np.concatenate([ll.run(obs=row[None])["wheel_speeds"] for row in obs])
    sweep = rng.uniform(-1, 1, (n, 4, 2)) * top
    s = rng.uniform(-1, 1, (n, 1))
    fixed = np.stack(
        [
            np.full((n, 2), top),  # full speed ahead
            np.concatenate([s, s], axis=1) * top,  # a straight line: the no-turn branch
            np.concatenate([-s, s], axis=1) * top,  # a spin in place
            np.zeros((n, 2)),  # standing still
            obs[:, nb + 2 : nb + 4],  # keep the current speeds
        ],
        axis=1,
    )
    commands = np.concatenate([learned[:, None], fixed, sweep], axis=1).astype(np.float32)
    return {"obs": obs, "commands": commands}


def load_pairs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N*M, ll_obs_dim) observation rows, their (N*M, 2) commands, one pair per row, and
    (N*M,) whether the command is the shipped LL's."""
    with np.load(PAIRS) as data:
        obs, commands = data["obs"], data["commands"]
    n, m = commands.shape[:2]
    learned = np.zeros((n, m), bool)
    learned[:, 0] = True
    return np.repeat(obs, m, axis=0), commands.reshape(-1, 2), learned.ravel()


if __name__ == "__main__":
    PAIRS.parent.mkdir(exist_ok=True)
    np.savez_compressed(PAIRS, **make_pairs(Spec()))
    print(f"wrote {PAIRS}")

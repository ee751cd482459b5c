"""Worlds prepared for fast training: a floor plan with its grid backend and pose samplers."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pew_runtime.contract.spec import Spec
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.generate import generate_world
from sim_bridge.worlds.splits import TRAIN_SEEDS

# Policies train on worlds from here on, disjoint from the PEW data set's worlds (which start at
# TRAIN_SEEDS.start), as the paper trains its policies in "10 additional environments".
POLICY_WORLD_OFFSET = 100


def policy_world_seeds(n: int) -> tuple[int, ...]:
    start = TRAIN_SEEDS.start + POLICY_WORLD_OFFSET
    return tuple(range(start, start + n))


class NavWorld:
    """One world, rasterised once, with the batched lidar/collision/kinematics backend."""

    def __init__(self, world: World, spec: Spec) -> None:
        self.world = world
        self.spec = spec
        # One numba thread: the torch learner holds the other core (2 threads are 2-4x slower
        # than 1 when the cores are shared, measured in benchmarks/bench_sim.py).
        self.backend = GridWorldBackend.from_world(world, spec, threads=1)

    @classmethod
    def from_seed(cls, seed: int, spec: Spec) -> NavWorld:
        return cls(generate_world(seed), spec)

    def is_blocked(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: the point lies in an occupied cell or outside the grid."""
        grid = self.backend.grid
        cell = grid.world_to_cell(np.asarray(xy, dtype=float).reshape(-1, 2))
        rows, cols = grid.shape
        inside = (cell[:, 0] >= 0) & (cell[:, 0] < rows) & (cell[:, 1] >= 0) & (cell[:, 1] < cols)
        out = np.ones(len(cell), dtype=bool)
        out[inside] = grid.occupied[cell[inside, 0], cell[inside, 1]]
        return out

    def sample_free_poses(self, rng: np.random.Generator, n: int, clearance: float) -> np.ndarray:
        """Uniform collision-free poses (n, 3) by rejection, in batches (most of a home is free)."""
        width, height = self.world.size_m
        found: list[np.ndarray] = []
        have = 0
        for _ in range(1000):
            m = 4 * n + 16
            cand = np.column_stack(
                [
                    rng.uniform(0, width, m),
                    rng.uniform(0, height, m),
                    rng.uniform(-math.pi, math.pi, m),
                ]
            )
            ok = cand[~self.backend.collides(cand[:, :2], margin=clearance)]
            found.append(ok)
            have += len(ok)
            if have >= n:
                return np.concatenate(found)[:n]
        raise ValueError(f"world {self.world.name!r} has too little free space for {n} poses")

    def sample_near(
        self,
        rng: np.random.Generator,
        centres: np.ndarray,
        min_dist: float,
        half_square: float,
        clearance: float,
    ) -> np.ndarray:
        """One free point per centre (N, 2), at least ``min_dist`` away and inside the square of
        half side ``half_square`` around it (the paper's LL subgoal distribution, IV-A)."""
        centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        out = np.full_like(centres, np.nan)
        todo = np.arange(len(centres))
        for _ in range(200):
            cand = centres[todo] + rng.uniform(-half_square, half_square, (len(todo), 2))
            ok = np.hypot(*(cand - centres[todo]).T) >= min_dist
            ok &= ~self.backend.collides(cand, margin=clearance)
            out[todo[ok]] = cand[ok]
            todo = todo[~ok]
            if not len(todo):
                return out
        raise ValueError(f"no free point {min_dist}-{half_square} m around {len(todo)} poses")


def load_nav_worlds(seeds: Sequence[int], spec: Spec) -> list[NavWorld]:
    return [NavWorld.from_seed(s, spec) for s in seeds]

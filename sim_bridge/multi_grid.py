"""Lidar and collision for robots spread over many worlds, in one kernel call per tick.

A training env on a stream of homes has one world per slot, so a per-world loop makes 16
numba calls per tick for each of cast and collision, each for a single robot: the call overhead
was half the HL env's time (``benchmarks/bench_hl_env.py``). :class:`MultiGrid` keeps every
world's occupancy grid in one padded stack and runs each robot against its own grid, with the
same kernels as :class:`sim_bridge.fast_backend.GridWorldBackend` (``_march_clear``,
``_collides``),
so its ranges and collision flags are bit-identical to the per-world calls (tested).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from sim_bridge.fast_backend import (
    _FASTMATH,
    GridWorldBackend,
    _collides,
    _finish_range,
    _march_clear,
)


@nb.njit(cache=True, fastmath=_FASTMATH)
def _cast_multi(
    stack: np.ndarray,
    clear_stack: np.ndarray,
    shapes: np.ndarray,
    origins: np.ndarray,
    resolution: float,
    world_idx: np.ndarray,
    poses: np.ndarray,
    beam_cos: np.ndarray,
    beam_sin: np.ndarray,
    range_min: float,
    range_max: float,
    out: np.ndarray,
) -> None:
    n, beams = out.shape
    t_max = range_max / resolution
    for i in range(n):
        w = world_idx[i]
        occ = stack[w, : shapes[w, 0], : shapes[w, 1]]
        clear = clear_stack[w, : shapes[w, 0], : shapes[w, 1]]
        gx = (poses[i, 0] - origins[w, 0]) / resolution
        gy = (poses[i, 1] - origins[w, 1]) / resolution
        cy, sy = math.cos(poses[i, 2]), math.sin(poses[i, 2])
        for j in range(beams):
            # The same direction arithmetic as _cast_grid_body, so ranges are bit-identical.
            dx = cy * beam_cos[j] - sy * beam_sin[j]
            dy = sy * beam_cos[j] + cy * beam_sin[j]
            t = _march_clear(occ, clear, gx, gy, dx, dy, t_max)
            out[i, j] = _finish_range(t * resolution, t >= 0.0, range_min, range_max)


@nb.njit(cache=True, fastmath=_FASTMATH)
def _collides_multi(
    stack: np.ndarray,
    shapes: np.ndarray,
    origins: np.ndarray,
    resolution: float,
    world_idx: np.ndarray,
    xy: np.ndarray,
    radius: float,
    out: np.ndarray,
) -> None:
    for i in range(xy.shape[0]):
        w = world_idx[i]
        occ = stack[w, : shapes[w, 0], : shapes[w, 1]]
        _collides(
            occ, origins[w, 0], origins[w, 1], resolution, xy[i : i + 1], radius, out[i : i + 1]
        )


class MultiGrid:
    """The grids of ``backends`` (one resolution, one spec) for batched per-robot queries."""

    def __init__(self, backends: list[GridWorldBackend]) -> None:
        if not backends:
            raise ValueError("MultiGrid needs at least one world")
        self.spec = backends[0].spec
        self.resolution = backends[0]._res
        self.beam_angles = backends[0].beam_angles
        self._beam_cos, self._beam_sin = backends[0]._beam_cos, backends[0]._beam_sin
        self._backends = list(backends)
        self._restack()

    def _restack(self) -> None:
        shapes = np.array([b._occ.shape for b in self._backends], dtype=np.int64)
        rows, cols = shapes.max(axis=0)
        stack = np.zeros((len(self._backends), rows, cols), dtype=np.uint8)
        clear = np.zeros((len(self._backends), rows, cols), dtype=np.float32)
        for k, b in enumerate(self._backends):
            stack[k, : b._occ.shape[0], : b._occ.shape[1]] = b._occ
            clear[k, : b._occ.shape[0], : b._occ.shape[1]] = b._clear
        self._stack, self._clear, self._shapes = stack, clear, shapes
        self._origins = np.array([b._origin for b in self._backends], dtype=np.float64)

    def set(self, i: int, backend: GridWorldBackend) -> None:
        """World ``i`` is now ``backend``'s grid (a slot moved to a fresh home)."""
        if backend._res != self.resolution or backend.spec != self.spec:
            raise ValueError("every world of a MultiGrid needs the same resolution and spec")
        self._backends[i] = backend
        r, c = backend._occ.shape
        if r > self._stack.shape[1] or c > self._stack.shape[2]:
            self._restack()
            return
        self._stack[i] = 0
        self._stack[i, :r, :c] = backend._occ
        self._clear[i] = 0
        self._clear[i, :r, :c] = backend._clear
        self._shapes[i] = (r, c)
        self._origins[i] = backend._origin

    def cast(self, world_idx: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(N, beams) float32 ranges, robot i in world ``world_idx[i]``."""
        poses = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 3)
        idx = np.ascontiguousarray(world_idx, dtype=np.int64)
        out = np.empty((len(poses), self.beam_angles.size), dtype=np.float32)
        lidar = self.spec.lidar
        _cast_multi(
            self._stack, self._clear, self._shapes, self._origins, self.resolution, idx, poses,
            self._beam_cos, self._beam_sin, lidar.range_min, lidar.range_max, out,
        )  # fmt: skip
        return out

    def collides(self, world_idx: np.ndarray, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool, as :meth:`GridWorldBackend.collides` in each robot's own world."""
        batch = np.ascontiguousarray(np.atleast_2d(xy), dtype=np.float64)
        idx = np.ascontiguousarray(world_idx, dtype=np.int64)
        out = np.empty(batch.shape[0], dtype=np.bool_)
        radius = self.spec.robot.body_radius + margin
        _collides_multi(
            self._stack, self._shapes, self._origins, self.resolution, idx, batch, radius, out
        )
        return out

"""Lidar and collision for robots spread over many worlds, in one kernel call per tick.

A training env on a stream of homes has one world per slot, so a per-world loop makes 16
numba calls per tick for each of cast and collision, each for a single robot, and their call
overhead becomes a large share of the HL env's time (``benchmarks/bench_hl_env.py --profile``
shows where a step's time goes). :class:`MultiGrid` keeps every world's occupancy grid in one
padded stack and runs each robot against its own grid, with the same kernels as
:class:`sim_bridge.grid.fast_backend.GridWorldBackend` (``scan_row``, ``collides``), so its
ranges and collision flags are bit-identical to the per-world calls (tested).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sim_bridge.grid.fast_backend import FASTMATH, GridWorldBackend, collides, scan_row


@nb.njit(cache=True, fastmath=FASTMATH)
def cast_multi(
    stack: np.ndarray,
    shapes: np.ndarray,
    origins: np.ndarray,
    resolution: float,
    segments: np.ndarray,
    starts: np.ndarray,
    tiles: np.ndarray,
    world_idx: np.ndarray,
    poses: np.ndarray,
    beam_cos: np.ndarray,
    beam_sin: np.ndarray,
    angle_min: float,
    increment: float,
    range_min: float,
    range_max: float,
    out: np.ndarray,
) -> None:
    n, beams = out.shape
    scratch = np.empty((3, beams))
    for i in range(n):
        w = world_idx[i]
        # World w's segments and tile starts (offsets into the shared arrays).
        scan_row(
            stack[w, : shapes[w, 0], : shapes[w, 1]], segments[tiles[w, 2] : tiles[w, 3]],
            starts[tiles[w, 4] : tiles[w, 4] + tiles[w, 0] * tiles[w, 1] + 1],
            tiles[w, 0], tiles[w, 1], origins[w, 0], origins[w, 1], resolution, poses[i],
            beam_cos, beam_sin, angle_min, increment, range_min, range_max, scratch, out[i],
        )  # fmt: skip


@nb.njit(cache=True, fastmath=FASTMATH)
def collides_multi(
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
        collides(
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
        for k, b in enumerate(self._backends):
            stack[k, : b._occ.shape[0], : b._occ.shape[1]] = b._occ
        self._stack, self._shapes = stack, shapes
        self._origins = np.array([b._origin for b in self._backends], dtype=np.float64)
        self._stack_faces()

    def _stack_faces(self) -> None:
        """Every world's face table in one pair of arrays; per world ``_tiles`` holds (tile
        rows, tile cols, first and end segment, first tile start)."""
        faces = [b._faces for b in self._backends]
        self._segments = np.concatenate([f.segments for f in faces]).reshape(-1, 5)
        self._starts = np.concatenate([f.starts for f in faces])
        self._tiles = np.zeros((len(faces), 5), dtype=np.int64)
        seg_at = start_at = 0
        for k, f in enumerate(faces):
            m = len(f.segments)
            self._tiles[k] = (f.tile_rows, f.tile_cols, seg_at, seg_at + m, start_at)
            seg_at, start_at = seg_at + m, start_at + len(f.starts)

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
        self._shapes[i] = (r, c)
        self._origins[i] = backend._origin
        self._stack_faces()

    def kernel_arrays(self) -> tuple:
        """What :func:`cast_multi` and :func:`collides_multi` read of every world, for
        kernels that call them per robot (training.envs.hl_rollout)."""
        return (
            self._stack, self._shapes, self._origins, self.resolution, self._segments,
            self._starts, self._tiles,
        )  # fmt: skip

    def cast(self, world_idx: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(N, beams) float32 ranges, robot i in world ``world_idx[i]``."""
        poses = np.ascontiguousarray(poses, dtype=np.float64).reshape(-1, 3)
        idx = np.ascontiguousarray(world_idx, dtype=np.int64)
        out = np.empty((len(poses), self.beam_angles.size), dtype=np.float32)
        lidar = self.spec.lidar
        cast_multi(
            self._stack, self._shapes, self._origins, self.resolution, self._segments,
            self._starts, self._tiles, idx, poses, self._beam_cos, self._beam_sin,
            lidar.angle_min, lidar.angle_increment, lidar.range_min, lidar.range_max, out,
        )  # fmt: skip
        return out

    def collides(self, world_idx: np.ndarray, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool, as :meth:`GridWorldBackend.collides` in each robot's own world."""
        batch = np.ascontiguousarray(np.atleast_2d(xy), dtype=np.float64)
        idx = np.ascontiguousarray(world_idx, dtype=np.int64)
        out = np.empty(batch.shape[0], dtype=np.bool_)
        radius = self.spec.robot.body_radius + margin
        collides_multi(
            self._stack, self._shapes, self._origins, self.resolution, idx, batch, radius, out
        )
        return out

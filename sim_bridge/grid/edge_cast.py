"""The grid lidar by the occupied cells' faces: every beam of a scan at once, per robot.

A beam's range on the grid is the distance to the first occupied cell it enters, and it enters
one only through a face between a free cell and an occupied one that faces the robot. So a
scan is, per beam, the nearest such face along it. :func:`front_faces` lists a grid's faces once
per world (collinear faces merged into segments, binned by tiles of ``TILE`` cells);
:func:`cast_faces` then takes the segments within range that face the robot, finds from each
one's angular extent the few beams that can cross it and keeps each beam's nearest crossing.
A cell walk visits every cell a beam passes; here each segment costs only the beams it spans
(``benchmarks/bench_sim.py`` times the backend; docs/results.md, "Worlds, backends and the
bridge").

The beam directions are the products of the robot's and the beam's cosines and sines that a
cell walk uses, the crossing is decided by an exact test on them (the angular extent only picks
candidates, widened past the bound of the fast arctangent), and a crossing's distance is one
division, ``(face - start) / direction``. A cell walk sums its cell steps instead, so the two
agree to float64 rounding; tests/test_edge_cast.py holds the float32 ranges to the plain cell
walk's on random grids and homes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

# Tile side (cells) for picking the segments near a robot; faces are also split at tile
# edges. Speed only: any size gives the same ranges.
TILE = 32
# Half-width (rad) by which a segment's angular extent is widened before it picks beams: above
# _atan2_fast's error (under 1.2e-5 rad, tested) and the angles' rounding.
_PAD = 1e-4
_TWO_PI = 2.0 * math.pi

# Columns of a segment row: axis (0: the face lies on the line x = coord, 1: y = coord), the
# line's coordinate, the extent along the other axis [lo, hi], and the side the robot must be
# on to see it (+1: coordinate above the robot's, -1: below), all in cells.
SEG_AXIS, SEG_COORD, SEG_LO, SEG_HI, SEG_SIDE = range(5)


@dataclass(frozen=True)
class FaceTable:
    """A grid's front faces: ``segments`` (m, 5) sorted by tile, and per tile ``starts`` into
    them (``starts[t]:starts[t + 1]``, tiles numbered ``row * tile_cols + col``)."""

    segments: np.ndarray
    starts: np.ndarray
    tile_rows: int
    tile_cols: int


@nb.njit(cache=True)
def _faces_along(
    grid: np.ndarray,
    axis: int,
    tile: int,
    tile_cols: int,
    out: np.ndarray,
    tiles: np.ndarray,
    m: int,
) -> int:
    """The faces on the lines between columns ``c - 1`` and ``c`` of ``grid``, merged along its
    rows and cut at tile edges, written from row ``m`` of ``out``; returns the new count (with
    an empty ``out`` it only counts). ``grid`` is the occupancy grid for ``axis`` 0 (faces on
    x = c) and its transpose for ``axis`` 1 (faces on y = c), so one loop serves both."""
    rows, cols = grid.shape
    fill = out.shape[0] > 0
    for c in range(1, cols):
        for side in (1, -1):
            # side +1: occupied at c, free at c - 1 (seen from below c); -1 the other way.
            occupied = c if side == 1 else c - 1
            free = c - 1 if side == 1 else c
            r = 0
            while r < rows:
                if not (grid[r, occupied] and not grid[r, free]):
                    r += 1
                    continue
                end = r + 1
                while end < rows and end % tile and grid[end, occupied] and not grid[end, free]:
                    end += 1
                if fill:
                    out[m, 0], out[m, 1], out[m, 2], out[m, 3] = axis, c, r, end
                    out[m, 4] = side
                    # the tile of the occupied cells, numbered row * tile_cols + col
                    if axis == 0:
                        tiles[m] = (r // tile) * tile_cols + occupied // tile
                    else:
                        tiles[m] = (occupied // tile) * tile_cols + r // tile
                m += 1
                r = end
    return m


@nb.njit(cache=True)
def _faces(occ: np.ndarray, tile: int, out: np.ndarray, tiles: np.ndarray) -> int:
    """Write the merged face segments of ``occ`` and their tiles; returns how many. With an
    empty ``out`` it only counts."""
    tile_cols = occ.shape[1] // tile + 1
    m = _faces_along(occ, 0, tile, tile_cols, out, tiles, 0)
    return _faces_along(occ.T, 1, tile, tile_cols, out, tiles, m)


def front_faces(occ: np.ndarray, tile: int = TILE) -> FaceTable:
    """The face table of an occupancy grid ``occ`` (rows = y, cols = x, nonzero = occupied)."""
    occ = np.ascontiguousarray(occ, dtype=np.uint8)
    if occ.ndim != 2:
        raise ValueError(f"occupancy grid must be 2-D, got shape {occ.shape}")
    empty_out, empty_tiles = np.zeros((0, 5)), np.zeros(0, dtype=np.int64)
    m = _faces(occ, tile, empty_out, empty_tiles)
    segments, tiles = np.zeros((m, 5)), np.zeros(m, dtype=np.int64)
    _faces(occ, tile, segments, tiles)
    order = np.argsort(tiles, kind="stable")
    tile_rows, tile_cols = occ.shape[0] // tile + 1, occ.shape[1] // tile + 1
    starts = np.searchsorted(tiles[order], np.arange(tile_rows * tile_cols + 1))
    return FaceTable(
        np.ascontiguousarray(segments[order]), starts.astype(np.int64), tile_rows, tile_cols
    )


@nb.njit(cache=True, inline="always")
def _atan2_fast(y: float, x: float) -> float:
    """atan2 to within 1.2e-5 rad (Abramowitz and Stegun 4.4.47 on [0, 1], tested): the beam
    picking's angles, widened by _PAD, so the exact crossing test decides."""
    ax, ay = abs(x), abs(y)
    big = max(ax, ay)
    if big == 0.0:
        return 0.0
    a = min(ax, ay) / big
    s = a * a
    r = a * (0.9998660 + s * (-0.3302995 + s * (0.1801410 + s * (-0.0851330 + s * 0.0208351))))
    if ay > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    return -r if y < 0.0 else r


@nb.njit(cache=True)
def cast_faces(
    occ: np.ndarray,
    segments: np.ndarray,
    starts: np.ndarray,
    tile_rows: int,
    tile_cols: int,
    tile: int,
    gx: float,
    gy: float,
    cos_yaw: float,
    sin_yaw: float,
    yaw: float,
    beam_cos: np.ndarray,
    beam_sin: np.ndarray,
    angle_min: float,
    increment: float,
    t_max: float,
    bdx: np.ndarray,
    bdy: np.ndarray,
    out_t: np.ndarray,
) -> None:
    """Per beam, the distance in cells from grid point ``(gx, gy)`` to the first occupied
    cell (-1 for none within ``t_max``; 0 from inside one or outside the grid, which counts as
    solid). ``bdx``/``bdy``: scratch (beams,)."""
    beams = out_t.shape[0]
    rows, cols = occ.shape
    c0, r0 = math.floor(gx), math.floor(gy)
    if c0 < 0 or c0 >= cols or r0 < 0 or r0 >= rows or occ[r0, c0]:
        out_t[:] = 0.0
        return
    for j in range(beams):
        out_t[j] = np.inf
        bdx[j] = cos_yaw * beam_cos[j] - sin_yaw * beam_sin[j]
        bdy[j] = sin_yaw * beam_cos[j] + cos_yaw * beam_sin[j]
    tx0 = max(0, math.floor((gx - t_max) / tile))
    tx1 = min(tile_cols - 1, math.floor((gx + t_max) / tile))
    ty0 = max(0, math.floor((gy - t_max) / tile))
    ty1 = min(tile_rows - 1, math.floor((gy + t_max) / tile))
    for ty in range(ty0, ty1 + 1):
        for t in range(ty * tile_cols + tx0, ty * tile_cols + tx1 + 1):
            for k in range(starts[t], starts[t + 1]):
                vertical = segments[k, SEG_AXIS] == 0.0
                lo, hi, side = segments[k, SEG_LO], segments[k, SEG_HI], segments[k, SEG_SIDE]
                d = segments[k, SEG_COORD] - (gx if vertical else gy)
                if d * side < 0.0 or abs(d) > t_max:
                    continue  # faces away, or all of it beyond the range
                if vertical:
                    a0, a1 = _atan2_fast(lo - gy, d), _atan2_fast(hi - gy, d)
                else:
                    a0, a1 = _atan2_fast(d, lo - gx), _atan2_fast(d, hi - gx)
                span = a1 - a0  # the segment subtends less than pi: the short way round
                if span > math.pi:
                    span -= _TWO_PI
                elif span < -math.pi:
                    span += _TWO_PI
                first = (a0 if span > 0.0 else a1) - yaw - angle_min
                first -= _TWO_PI * math.floor(first / _TWO_PI)  # in [0, 2 pi)
                for turn in (-_TWO_PI, 0.0, _TWO_PI):
                    j0 = max(0, math.floor((first + turn - _PAD) / increment))
                    j1 = min(beams - 1, math.ceil((first + turn + abs(span) + _PAD) / increment))
                    for j in range(j0, j1 + 1):
                        if vertical:
                            along, across = bdx[j], bdy[j]
                            start_across = gy
                        else:
                            along, across = bdy[j], bdx[j]
                            start_across = gx
                        if along * side <= 0.0:
                            continue
                        dist = d / along
                        at = start_across + dist * across
                        if at < lo or at > hi or dist >= out_t[j]:
                            continue
                        # Through a cell corner exactly, the walk steps along y first, so
                        # it enters the cell beyond a face on x = const only if it lies on
                        # the y-side the ray moves to: a closed end only on that side.
                        if vertical and (at == hi if across > 0.0 else at == lo and across < 0.0):
                            continue
                        out_t[j] = dist
    for j in range(beams):
        if out_t[j] > t_max:
            out_t[j] = -1.0

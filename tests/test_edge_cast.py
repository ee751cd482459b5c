"""The grid lidar by faces (sim_bridge.grid.edge_cast) against the plain cell walk it replaced."""

from __future__ import annotations

import math
from dataclasses import replace

import numba as nb
import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.edge_cast import _atan2_fast, front_faces
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.floorplan import OccupancyGrid


@nb.njit(cache=True)
def _walk(occ: np.ndarray, gx: float, gy: float, dx: float, dy: float, t_max: float) -> float:
    """Amanatides-Woo, cell by cell: the distance (cells) to the first occupied cell entered,
    -1 for none within t_max or on leaving the grid, 0 from inside one or outside the grid."""
    rows, cols = occ.shape
    c, r = math.floor(gx), math.floor(gy)
    if c < 0 or c >= cols or r < 0 or r >= rows or occ[r, c]:
        return 0.0
    step_c, step_r = (1 if dx > 0 else -1), (1 if dy > 0 else -1)
    next_x = ((c + 1 - gx) / dx if dx > 0 else (gx - c) / -dx) if dx != 0 else 1e30
    next_y = ((r + 1 - gy) / dy if dy > 0 else (gy - r) / -dy) if dy != 0 else 1e30
    delta_x = abs(1.0 / dx) if dx != 0 else 1e30
    delta_y = abs(1.0 / dy) if dy != 0 else 1e30
    while True:
        if next_x < next_y:
            t = next_x
            next_x += delta_x
            c += step_c
        else:
            t = next_y
            next_y += delta_y
            r += step_r
        if t > t_max or c < 0 or c >= cols or r < 0 or r >= rows:
            return -1.0
        if occ[r, c]:
            return t


def _walked_scan(backend: GridWorldBackend, pose: np.ndarray) -> np.ndarray:
    """The scan the cell walk gives, with the backend's beam directions and range rules."""
    lidar, res = backend.spec.lidar, backend._res
    gx, gy = (pose[0] - backend._origin[0]) / res, (pose[1] - backend._origin[1]) / res
    cy, sy = math.cos(pose[2]), math.sin(pose[2])
    out = np.empty(lidar.beams, dtype=np.float32)
    for j in range(lidar.beams):
        dx = cy * backend._beam_cos[j] - sy * backend._beam_sin[j]
        dy = sy * backend._beam_cos[j] + cy * backend._beam_sin[j]
        t = _walk(backend._occ, gx, gy, dx, dy, lidar.range_max / res)
        d = t * res
        out[j] = np.inf if t < 0 or d > lidar.range_max else max(d, lidar.range_min)
    return out


def _random_grid(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """Rooms of random rectangles and specks, so rays cross open space, clutter and edges."""
    occ = np.zeros((rows, cols), dtype=np.uint8)
    for _ in range(rng.integers(3, 12)):
        r, c = rng.integers(0, rows), rng.integers(0, cols)
        occ[r : r + rng.integers(1, 25), c : c + rng.integers(1, 25)] = 1
    occ[rng.random((rows, cols)) < 0.004] = 1
    return occ


def _spec(fov_deg: float, beams: int) -> Spec:
    lidar = replace(DEFAULT_SPEC.lidar, fov_deg=fov_deg, beams=beams, policy_beams=beams // 9)
    return replace(DEFAULT_SPEC, lidar=lidar)


@nb.njit(cache=True)
def _grazes_a_corner(gx: float, gy: float, dx: float, dy: float, t_end: float) -> bool:
    """Whether the ray passes within 1e-9 cells of a cell corner before ``t_end``: there the
    walk's summed steps and the faces' one division may round a tie either way."""
    for along, across, d_along, d_across in ((gx, gy, dx, dy), (gy, gx, dy, dx)):
        if abs(d_along) < 1e-12:
            continue
        k = math.floor(along) + (1 if d_along > 0 else 0)
        while True:
            t = (k - along) / d_along
            if t > t_end:
                break
            y = across + t * d_across
            if abs(y - round(y)) < 1e-9:
                return True
            k += 1 if d_along > 0 else -1
    return False


# The faces' one division per ray and the walk's summed steps are two roundings of the same
# distance, in kernels whose fastmath code the CPU decides: a range may land a float32
# rounding step either side.
F32_RTOL = 4 * float(np.finfo(np.float32).eps)


def _beam_dirs(backend: GridWorldBackend, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    cy, sy = math.cos(yaw), math.sin(yaw)
    bc, bs = backend._beam_cos, backend._beam_sin
    return cy * bc - sy * bs, sy * bc + cy * bs


@pytest.mark.parametrize(
    "spec",
    [DEFAULT_SPEC, _spec(270.0, 360), _spec(90.0, 180), _spec(360.0, 720)],
    ids=["360-deg-360", "270-deg-360", "90-deg-180", "360-deg-720"],
)
def test_face_cast_equals_the_plain_cell_walk(spec: Spec) -> None:
    """Random grids (rooms, clutter, single-cell specks, tile-edge runs), poses anywhere in and
    around them: the same float32 ranges as walking the cells one by one to within a few
    rounding steps, the same misses and the same range_min from inside or outside. From cell
    corners with axis-aligned headings (rays through corners on purpose) only rounding-level
    ties may differ."""
    rng = np.random.default_rng(11)
    compared = hits = ties = 0
    res, origin = 0.05, (-1.3, 0.7)
    for _ in range(10):
        rows, cols = int(rng.integers(8, 140)), int(rng.integers(8, 140))
        occ = _random_grid(rng, rows, cols)
        backend = GridWorldBackend(OccupancyGrid(occ.astype(bool), res, origin), spec)
        poses = np.column_stack(
            [
                rng.uniform(-1.5, cols * res - 1.1, 40),
                rng.uniform(0.5, rows * res + 0.9, 40),
                rng.uniform(-math.pi, math.pi, 40),
            ]
        )
        poses[:8, :2] = np.round(poses[:8, :2] / res) * res + origin  # on cell corners
        poses[:8, 2] = rng.integers(-4, 5, 8) * math.pi / 4  # through corners
        got = backend.cast(poses)
        for k, (pose, scan) in enumerate(zip(poses, got, strict=True)):
            want = _walked_scan(backend, pose)
            compared += 1
            hits += int(np.isfinite(want).sum())
            if k >= 8:  # inf (a miss) only where the walk misses
                np.testing.assert_allclose(scan, want, rtol=F32_RTOL, atol=0)
                continue
            gx, gy = (pose[0] - origin[0]) / res, (pose[1] - origin[1]) / res
            dx, dy = _beam_dirs(backend, pose[2])
            t_max = spec.lidar.range_max / res
            for j in np.flatnonzero(~np.isclose(scan, want, rtol=F32_RTOL, atol=0)):
                ends = [t_max if math.isinf(v) else v / res for v in (scan[j], want[j])]
                assert _grazes_a_corner(gx, gy, dx[j], dy[j], max(ends)), (pose, j)
                ties += 1
    assert compared == 400 and hits > 100 * spec.lidar.beams
    assert ties < 0.01 * hits


def test_face_cast_equals_the_walk_in_generated_homes() -> None:
    """Training homes (walls, turned furniture, doors): the serial and parallel builds and the
    cell walk give the same scans from free poses."""
    from sim_bridge.worlds.generate import generate_world

    rng = np.random.default_rng(3)
    for seed in (5, 6):
        world = generate_world(seed)
        backend = GridWorldBackend.from_world(world)
        serial = GridWorldBackend.from_world(world, threads=1)
        free = np.argwhere(~backend.grid.occupied)
        cells = free[rng.integers(0, len(free), 30)]
        poses = np.column_stack(
            [
                backend._origin[0] + (cells[:, 1] + rng.random(30)) * backend._res,
                backend._origin[1] + (cells[:, 0] + rng.random(30)) * backend._res,
                rng.uniform(-math.pi, math.pi, 30),
            ]
        )
        got = backend.cast(poses)
        np.testing.assert_array_equal(got, serial.cast(poses))
        for pose, scan in zip(poses, got, strict=True):
            want = _walked_scan(backend, pose)
            assert np.array_equal(np.isinf(scan), np.isinf(want))
            np.testing.assert_allclose(scan[np.isfinite(want)], want[np.isfinite(want)], atol=1e-6)


def test_front_faces_merge_runs_and_split_at_tiles() -> None:
    """One 3 x 40 block: four faces, the two long ones split where tiles of 16 cells end."""
    occ = np.zeros((10, 60), dtype=np.uint8)
    occ[4:7, 5:45] = 1
    table = front_faces(occ, tile=16)
    seg = table.segments
    vertical, horizontal = seg[seg[:, 0] == 0], seg[seg[:, 0] == 1]
    assert sorted(map(tuple, vertical[:, 1:].tolist())) == [(5, 4, 7, 1), (45, 4, 7, -1)]
    # y = 4 (seen from below, side +1) and y = 7 (from above, -1), x 5..45 cut at 16 and 32
    for y, side in ((4, 1), (7, -1)):
        runs = sorted((lo, hi) for c, lo, hi, s in horizontal[:, 1:] if c == y and s == side)
        assert runs == [(5, 16), (16, 32), (32, 45)]
    # every segment sits in the tile that holds its occupied cells
    assert table.starts[-1] == len(seg) and np.all(np.diff(table.starts) >= 0)
    with pytest.raises(ValueError, match="2-D"):
        front_faces(np.zeros(5))


def test_fast_arctangent_is_within_its_bound() -> None:
    a = np.random.default_rng(0).uniform(-math.pi, math.pi, 20000)
    r = np.random.default_rng(1).uniform(0.01, 100, 20000)
    y, x = r * np.sin(a), r * np.cos(a)
    err = np.array([_atan2_fast(yi, xi) for yi, xi in zip(y, x, strict=True)]) - np.arctan2(y, x)
    err = np.abs((err + math.pi) % (2 * math.pi) - math.pi)
    assert err.max() < 1.2e-5
    assert _atan2_fast(0.0, 0.0) == 0.0 and abs(_atan2_fast(0.0, -1.0) - math.pi) < 1e-6

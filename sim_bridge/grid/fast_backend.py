"""The training backend: lidar, collision and diff-drive kinematics for many robots at once.

RL on two cores lives or dies by environment throughput, so everything here works on batches of
robots and runs in numba kernels over the rasterised floor plan (:func:`rasterize`), with no physics
engine. It follows the same conventions as :class:`sim_bridge.bridge.pybullet_sim.PybulletSim`:

* poses are ``(N, 3)`` arrays of ``(x, y, yaw)`` in the world frame (origin lower-left, x right,
  y up);
* ranges are float32, from the robot centre, beam ``i`` at ``angle_min + i * angle_increment``
  in the robot frame, ``inf`` where nothing is hit within ``range_max`` (a beam that leaves the
  grid has hit nothing, as in pybullet where nothing is built outside the plan) and clipped up to
  ``range_min`` for closer hits (a ray starting inside an obstacle reads ``range_min``);
* wheel speeds are ``(N, 2)`` ``(left, right)`` in rad/s, positive rolling forward.

Geometry. ``rasterize`` marks a cell when its centre lies inside a box, so an occupied region's
edge is within half a cell of the true box face. The grid lidar finds the first occupied cell
each beam enters exactly (by the cells' faces, :mod:`sim_bridge.grid.edge_cast`) and returns the
distance to that cell's *boundary*, not its centre, so away from grazing incidence it
agrees with exact geometry to within half a cell (0.025 m at 0.05 m cells).
``cast(..., source="boxes")`` intersects the analytic boxes instead (exact, slower, needs the
boxes). Collision tests the robot disc against the occupied cells' squares exactly, so it is
exact with respect to the grid and within half a cell of the boxes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Literal

import numba as nb
import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.edge_cast import TILE, cast_faces, front_faces
from sim_bridge.worlds.floorplan import Box, OccupancyGrid, World, rasterize

# fastmath without 'nnan'/'ninf': inf is a legitimate range here, and with 'ninf' LLVM may fold
# comparisons against it away.
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
_ANGULAR_EPS = 1e-9

CastSource = Literal["grid", "boxes"]


# ----------------------------------------------------------------------------------- kernels
@nb.njit(cache=True, fastmath=FASTMATH, inline="always")
def _finish_range(distance: float, hit: bool, range_min: float, range_max: float) -> float:
    if not hit or distance > range_max:
        return np.inf
    return max(distance, range_min)


@nb.njit(cache=True, fastmath=FASTMATH, inline="always")
def scan_row(
    occ: np.ndarray,
    segments: np.ndarray,
    starts: np.ndarray,
    tile_rows: int,
    tile_cols: int,
    origin_x: float,
    origin_y: float,
    resolution: float,
    pose: np.ndarray,
    beam_cos: np.ndarray,
    beam_sin: np.ndarray,
    angle_min: float,
    increment: float,
    range_min: float,
    range_max: float,
    scratch: np.ndarray,
    out: np.ndarray,
) -> None:
    """One robot's ranges into ``out`` (beams,) from its world pose ``pose`` (x, y, yaw):
    the grid point, the face cast and the range rules, for this module's casters and
    :class:`sim_bridge.grid.multi_grid.MultiGrid`'s alike (so their ranges are the same bits).
    ``scratch``: (3, beams) float64."""
    yaw = pose[2]
    cast_faces(
        occ, segments, starts, tile_rows, tile_cols, TILE,
        (pose[0] - origin_x) / resolution, (pose[1] - origin_y) / resolution,
        math.cos(yaw), math.sin(yaw), yaw, beam_cos, beam_sin, angle_min, increment,
        range_max / resolution, scratch[0], scratch[1], scratch[2],
    )  # fmt: skip
    t = scratch[2]
    for j in range(out.shape[0]):
        out[j] = _finish_range(t[j] * resolution, t[j] >= 0.0, range_min, range_max)


def _cast_grid_body(
    occ: np.ndarray,
    segments: np.ndarray,
    starts: np.ndarray,
    tile_rows: int,
    tile_cols: int,
    origin_x: float,
    origin_y: float,
    resolution: float,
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
    for i in nb.prange(n):
        scratch = np.empty((3, beams))
        scan_row(
            occ, segments, starts, tile_rows, tile_cols, origin_x, origin_y, resolution,
            poses[i], beam_cos, beam_sin, angle_min, increment, range_min, range_max,
            scratch, out[i],
        )  # fmt: skip


@nb.njit(cache=True, fastmath=FASTMATH)
def _ray_box(x: float, y: float, dx: float, dy: float, box: np.ndarray, best: float) -> float:
    """Entry distance of a ray into an oriented box (slab test), or ``best`` if not nearer."""
    cx, cy, hx, hy, cos_b, sin_b, reach = box[0], box[1], box[2], box[3], box[4], box[5], box[6]
    ox, oy = x - cx, y - cy
    # Cheap reject: the ray's closest approach to the box centre is beyond its bounding circle,
    # or the box lies entirely behind the ray / farther than the best hit so far.
    along = ox * -dx + oy * -dy
    perp = ox * dy - oy * dx
    if abs(perp) > reach or along + reach < 0.0 or along - reach > best:
        return best
    px = cos_b * ox + sin_b * oy
    py = -sin_b * ox + cos_b * oy
    ddx = cos_b * dx + sin_b * dy
    ddy = -sin_b * dx + cos_b * dy
    t_near, t_far = -np.inf, np.inf
    for p, d, h in ((px, ddx, hx), (py, ddy, hy)):
        if abs(d) < 1e-12:
            if abs(p) > h:
                return best
            continue
        t1 = (-h - p) / d
        t2 = (h - p) / d
        if t1 > t2:
            t1, t2 = t2, t1
        t_near = max(t_near, t1)
        t_far = min(t_far, t2)
    if t_near > t_far or t_far < 0.0:
        return best
    return min(best, max(t_near, 0.0))


def _cast_boxes_body(
    boxes: np.ndarray,
    poses: np.ndarray,
    angles: np.ndarray,
    range_min: float,
    range_max: float,
    out: np.ndarray,
) -> None:
    n, beams = out.shape
    for k in nb.prange(n * beams):
        i = k // beams
        j = k - i * beams
        a = poses[i, 2] + angles[j]
        dx, dy = math.cos(a), math.sin(a)
        best = range_max + 1.0
        for b in range(boxes.shape[0]):
            best = _ray_box(poses[i, 0], poses[i, 1], dx, dy, boxes[b], best)
        out[i, j] = _finish_range(best, best <= range_max, range_min, range_max)


# Each caster is compiled twice. The serial build is what ``threads=1`` (every training job)
# runs, and it never touches OpenMP: numba's omp layer shares torch's libgomp, and setting its
# thread count back after a parallel call resets the OpenMP thread count of the calling thread,
# so torch's own kernels in the same thread would silently run on two threads again (a trainer
# with torch.set_num_threads(1) would keep a second core busy, slowing every other job).
_cast_grid = nb.njit(parallel=True, cache=True, fastmath=FASTMATH)(_cast_grid_body)
_cast_grid_serial = nb.njit(cache=True, fastmath=FASTMATH)(_cast_grid_body)
_cast_boxes = nb.njit(parallel=True, cache=True, fastmath=FASTMATH)(_cast_boxes_body)
_cast_boxes_serial = nb.njit(cache=True, fastmath=FASTMATH)(_cast_boxes_body)


# Serial on purpose: ~80 cells per robot is, for a whole batch, less work than a parallel
# region costs to start (and far less when a core is busy elsewhere).
@nb.njit(cache=True, fastmath=FASTMATH)
def collides(
    occ: np.ndarray,
    origin_x: float,
    origin_y: float,
    resolution: float,
    xy: np.ndarray,
    radius: float,
    out: np.ndarray,
) -> None:
    """Disc vs occupied-cell squares, exactly; cells outside the grid count as occupied."""
    rows, cols = occ.shape
    rg = radius / resolution
    for i in range(xy.shape[0]):
        gx = (xy[i, 0] - origin_x) / resolution
        gy = (xy[i, 1] - origin_y) / resolution
        hit = False
        for r in range(math.floor(gy - rg), math.floor(gy + rg) + 1):
            # Closest point of the row band [r, r + 1] to the centre, then of each cell in it.
            qy = min(max(gy, r), r + 1.0) - gy
            for c in range(math.floor(gx - rg), math.floor(gx + rg) + 1):
                solid = r < 0 or r >= rows or c < 0 or c >= cols or occ[r, c]
                if solid:
                    qx = min(max(gx, c), c + 1.0) - gx
                    if qx * qx + qy * qy <= rg * rg:
                        hit = True
                        break
            if hit:
                break
        out[i] = hit


@nb.njit(cache=True, fastmath=FASTMATH)
def diff_drive(
    poses: np.ndarray,
    wheels: np.ndarray,
    dt: float,
    wheel_radius: float,
    separation: float,
    max_speed: float,
    out: np.ndarray,
) -> None:
    for i in range(poses.shape[0]):
        wl = min(max(wheels[i, 0], -max_speed), max_speed)
        wr = min(max(wheels[i, 1], -max_speed), max_speed)
        v = wheel_radius * (wl + wr) / 2.0
        w = wheel_radius * (wr - wl) / separation
        x, y, yaw = poses[i, 0], poses[i, 1], poses[i, 2]
        new_yaw = yaw + w * dt
        if abs(w) < _ANGULAR_EPS:
            x += v * dt * math.cos(yaw)
            y += v * dt * math.sin(yaw)
        else:
            # Exact arc of constant (v, w) over dt, not an Euler step.
            x += v / w * (math.sin(new_yaw) - math.sin(yaw))
            y -= v / w * (math.cos(new_yaw) - math.cos(yaw))
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = math.atan2(math.sin(new_yaw), math.cos(new_yaw))


# ----------------------------------------------------------------------------------- API
def _box_table(boxes: Sequence[Box], min_height: float) -> np.ndarray:
    """(M, 7) float64 rows ``cx, cy, hx, hy, cos(yaw), sin(yaw), bounding radius``.

    Boxes lower than the lidar plane are left out: the pybullet lidar ray passes over them.
    """
    rows = [
        (b.cx, b.cy, b.hx, b.hy, math.cos(b.yaw), math.sin(b.yaw), math.hypot(b.hx, b.hy))
        for b in boxes
        if b.height > min_height
    ]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def _as_batch(array: np.ndarray | Sequence[float], width: int, name: str) -> np.ndarray:
    out = np.ascontiguousarray(array, dtype=np.float64)
    if out.ndim != 2 or out.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {out.shape}")
    return out


class GridWorldBackend:
    """Batched lidar, collision and kinematics on one occupancy grid.

    Args:
        grid: the rasterised floor plan (``rasterize(world, 0.05)``).
        spec: robot and lidar contract.
        boxes: the world's boxes, needed only for ``cast(..., source="boxes")``.
        threads: numba threads for the lidar kernels; ``None`` uses every core.
            More threads help only on cores nothing else uses: when another process keeps a
            core busy, every parallel region waits for its descheduled thread and the kernels
            run slower than on 1 thread, so pass ``threads=1`` when the env shares the cores
            with a learner or other workers (``benchmarks/bench_sim.py`` times both).
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        spec: Spec = DEFAULT_SPEC,
        *,
        boxes: Sequence[Box] | None = None,
        threads: int | None = None,
    ) -> None:
        limit = nb.config.NUMBA_NUM_THREADS
        if threads is not None and not 1 <= threads <= limit:
            raise ValueError(f"threads must be in [1, {limit}], got {threads}")
        self.threads = threads
        self.grid = grid
        self.spec = spec
        self._occ = np.ascontiguousarray(grid.occupied, dtype=np.uint8)
        self._origin = (float(grid.origin[0]), float(grid.origin[1]))
        self._res = float(grid.resolution)
        lidar = spec.lidar
        self.beam_angles = lidar.angle_min + np.arange(lidar.beams) * lidar.angle_increment
        self._beam_cos, self._beam_sin = np.cos(self.beam_angles), np.sin(self.beam_angles)
        # The grid lidar's faces (sim_bridge.grid.edge_cast), once per world.
        self._faces = front_faces(self._occ)
        self._boxes = None if boxes is None else _box_table(boxes, lidar.mount_height)

    @classmethod
    def from_world(
        cls,
        world: World,
        spec: Spec = DEFAULT_SPEC,
        resolution: float = 0.05,
        *,
        threads: int | None = None,
    ) -> GridWorldBackend:
        """Rasterise ``world`` and keep its boxes, so both lidar sources are available."""
        return cls(rasterize(world, resolution), spec, boxes=world.boxes, threads=threads)

    @contextmanager
    def _thread_count(self) -> Iterator[None]:
        """Run numba kernels with ``self.threads``, restoring the caller's setting after."""
        if self.threads is None or self.threads == 1:  # threads=1 runs the serial build
            yield
            return
        previous = nb.get_num_threads()
        nb.set_num_threads(self.threads)
        try:
            yield
        finally:
            nb.set_num_threads(previous)

    def cast(self, poses: np.ndarray, *, source: CastSource = "grid") -> np.ndarray:
        """Lidar ranges ``(N, beams)`` float32 for poses ``(N, 3)``; ``(beams,)`` for one pose.

        ``source="grid"`` casts on the occupancy grid by its cells' faces (fast, edge_cast);
        ``"boxes"`` intersects the analytic boxes at least as tall as the lidar plane (exact,
        cost grows with box count).
        """
        if source not in ("grid", "boxes"):
            raise ValueError(f"source must be 'grid' or 'boxes', got {source!r}")
        if source == "boxes" and self._boxes is None:
            raise ValueError("cast(source='boxes') needs the backend built with boxes")
        single = np.ndim(poses) == 1
        batch = _as_batch(np.atleast_2d(poses), 3, "poses")
        out = np.empty((batch.shape[0], self.beam_angles.size), dtype=np.float32)
        lidar = self.spec.lidar
        serial = self.threads == 1
        with self._thread_count():
            if source == "grid":
                ox, oy = self._origin
                f = self._faces
                (_cast_grid_serial if serial else _cast_grid)(
                    self._occ, f.segments, f.starts, f.tile_rows, f.tile_cols, ox, oy,
                    self._res, batch, self._beam_cos, self._beam_sin, lidar.angle_min,
                    lidar.angle_increment, lidar.range_min, lidar.range_max, out,
                )  # fmt: skip
            else:
                (_cast_boxes_serial if serial else _cast_boxes)(
                    self._boxes, batch, self.beam_angles, lidar.range_min, lidar.range_max, out
                )
        return out[0] if single else out

    def collides(self, xy: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: the robot disc (radius ``body_radius + margin``) at ``xy (N, 2)`` touches
        or overlaps an occupied cell or leaves the grid. Poses ``(N, 3)`` are accepted too."""
        batch = np.ascontiguousarray(np.atleast_2d(xy), dtype=np.float64)
        if batch.ndim != 2 or batch.shape[1] not in (2, 3):
            raise ValueError(f"xy must have shape (N, 2) or (N, 3), got {batch.shape}")
        out = np.empty(batch.shape[0], dtype=np.bool_)
        ox, oy = self._origin
        radius = self.spec.robot.body_radius + margin
        collides(self._occ, ox, oy, self._res, batch, radius, out)
        return out

    def step_diff_drive(self, poses: np.ndarray, wheel_speeds: np.ndarray, dt: float) -> np.ndarray:
        """New poses ``(N, 3)`` after ``dt`` s of constant wheel speeds ``(N, 2)`` rad/s.

        Speeds are clipped to ``max_wheel_speed``; the motion is the exact arc of the
        unicycle model, yaw wrapped to [-pi, pi]. Obstacles are not considered here.
        """
        batch = _as_batch(poses, 3, "poses")
        wheels = _as_batch(wheel_speeds, 2, "wheel_speeds")
        if wheels.shape[0] != batch.shape[0]:
            raise ValueError(f"{batch.shape[0]} poses but {wheels.shape[0]} wheel speed pairs")
        robot = self.spec.robot
        out = np.empty_like(batch)
        diff_drive(
            batch, wheels, float(dt), robot.wheel_radius, robot.wheel_separation,
            robot.max_wheel_speed, out,
        )  # fmt: skip
        return out

    def step(
        self, poses: np.ndarray, wheel_speeds: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control step for the batch: ``(new_poses, ranges, collided)`` at the new poses."""
        new_poses = self.step_diff_drive(poses, wheel_speeds, dt)
        return new_poses, self.cast(new_poses), self.collides(new_poses)

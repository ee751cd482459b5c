"""Reachability on the rasterised plan: free space, components, geodesics, start/goal pairs.

:func:`free_space` marks cells where the robot's disc clears every obstacle, components are
4-connected, and :func:`geodesic_distance` is a 16-neighbour Dijkstra (numba) over those cells
whose steps never cut a corner, so graph components and 4-connected components coincide.
:class:`WorldMap` bundles all of it and caches distance fields so thousands of queries cost one
Dijkstra per distinct start; :func:`sample_start_goal` draws navigation tasks from it.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from pew_runtime.contract.spec import RobotSpec
from sim_bridge.worlds.floorplan import OccupancyGrid, World, rasterize

RESOLUTION = 0.05  # m per cell of the reference raster (area, reachability, geodesics)
ROBOT_RADIUS = RobotSpec().body_radius


# --------------------------------------------------------------------------------------------
# Raster, area, free space


def plan_raster(world: World, resolution: float = RESOLUTION) -> OccupancyGrid:
    """``rasterize`` with every cell whose centre lies outside the plan marked occupied.

    ``rasterize`` sizes the grid with ``ceil(size / resolution)``, which float noise can turn
    into one extra row/column beyond the plan (``3 * 0.05 / 0.05 == 3.0000000000000004``); such
    a sliver has no walls around it and must not count as floor.
    """
    grid = rasterize(world, resolution)
    occupied = grid.occupied.copy()
    xs, ys = grid.cell_centers()
    occupied[:, xs > world.size_m[0]] = True
    occupied[ys > world.size_m[1], :] = True
    return OccupancyGrid(occupied=occupied, resolution=resolution, origin=grid.origin)


def area_m2(world: World, resolution: float = RESOLUTION) -> float:
    """Free floor area, m^2: raster cells not covered by any box, inside the plan.

    Generated homes have their outer walls on the plan's edge, so this is the floor inside the
    outer walls less interior walls and furniture.
    """
    grid = plan_raster(world, resolution)
    return float((~grid.occupied).sum()) * resolution**2


def _clearance(occupied: np.ndarray, res: float, *, pad_free: bool = False) -> np.ndarray:
    """Lower bound on metres from each cell centre to the nearest occupied cell (0 inside one).

    The EDT measures centre to centre; a square cell's boundary can be up to half its diagonal
    nearer, so that is subtracted: conservative off the axes, and along the axes the same whole
    number of cells for the 0.18 m robot at 0.05 m (5 cells from a wall face either way).
    ``pad_free`` treats beyond the array as free (for crops), else as occupied.
    """
    padded = np.pad(~occupied, 1, constant_values=pad_free)
    dist = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * res
    return np.where(occupied, 0.0, np.maximum(dist - res * math.sqrt(0.5), 0.0))


def clearance_map(grid: OccupancyGrid) -> np.ndarray:
    """Metres from each cell centre to the nearest obstacle (a lower bound; beyond the grid
    counts as occupied)."""
    return _clearance(grid.occupied, grid.resolution)


def free_mask(
    occupied: np.ndarray, res: float, radius: float, *, pad_free: bool = False
) -> np.ndarray:
    return ~occupied & (_clearance(occupied, res, pad_free=pad_free) >= radius - 1e-9)


def free_space(grid: OccupancyGrid, robot_radius: float = ROBOT_RADIUS) -> np.ndarray:
    """Cells where a disc of ``robot_radius`` centred on the cell touches no obstacle."""
    return free_mask(grid.occupied, grid.resolution, robot_radius)


def connected_components(free: np.ndarray) -> tuple[np.ndarray, int]:
    """4-connected components of a free mask: (labels with 0 = not free, count)."""
    labels, count = ndimage.label(free)
    return labels.astype(np.int32), int(count)


# --------------------------------------------------------------------------------------------
# Geodesic distances


def _neighbourhood() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """16 steps (dr, dc), their lengths in cells, and the two cells each one passes through.

    The straight steps 'pass through' their own start cell; the others through the cells their
    segment crosses. Requiring those free means no step cuts a corner, and every step can be
    replaced by 4-connected moves, so reachability equals 4-connectivity. With knight steps the
    path length overestimates the any-angle length by at most ~2.7 % (8-neighbour grids: 8.2 %).
    """
    moves, vias = [], []
    for dr in range(-2, 3):
        for dc in range(-2, 3):
            if (dr, dc) == (0, 0) or math.gcd(dr, dc) != 1:
                continue
            if abs(dr) + abs(dc) == 1:
                via = [(0, 0), (0, 0)]
            elif abs(dr) == abs(dc):
                via = [(dr, 0), (0, dc)]
            elif abs(dc) == 2:
                via = [(0, dc // 2), (dr, dc // 2)]
            else:
                via = [(dr // 2, 0), (dr // 2, dc)]
            moves.append((dr, dc))
            vias.append(via)
    costs = [math.hypot(dr, dc) for dr, dc in moves]
    return np.array(moves, np.int64), np.array(vias, np.int64), np.array(costs)


_MOVES, _VIAS, _COSTS = _neighbourhood()


@numba.njit(cache=True)
def _dijkstra(
    free: np.ndarray, start: int, moves: np.ndarray, vias: np.ndarray, costs: np.ndarray
) -> np.ndarray:
    """Distances in cells from flat index ``start`` to every cell (inf where unreachable)."""
    rows, cols = free.shape
    n = rows * cols
    dist = np.full(n, np.inf)
    done = np.zeros(n, dtype=np.bool_)
    cap = 4096
    heap_d = np.empty(cap)
    heap_i = np.empty(cap, dtype=np.int64)
    heap_d[0], heap_i[0], size = 0.0, start, 1
    dist[start] = 0.0
    while size > 0:
        d, u = heap_d[0], heap_i[0]
        size -= 1
        if size > 0:  # move the last entry to the root and sift it down
            last_d, last_i, k = heap_d[size], heap_i[size], 0
            while True:
                child = 2 * k + 1
                if child >= size:
                    break
                if child + 1 < size and heap_d[child + 1] < heap_d[child]:
                    child += 1
                if heap_d[child] >= last_d:
                    break
                heap_d[k], heap_i[k] = heap_d[child], heap_i[child]
                k = child
            heap_d[k], heap_i[k] = last_d, last_i
        if done[u]:
            continue  # stale entry (lazy deletion instead of decrease-key)
        done[u] = True
        ur, uc = u // cols, u % cols
        for m in range(moves.shape[0]):
            vr, vc = ur + moves[m, 0], uc + moves[m, 1]
            if vr < 0 or vr >= rows or vc < 0 or vc >= cols or not free[vr, vc]:
                continue
            if not (
                free[ur + vias[m, 0, 0], uc + vias[m, 0, 1]]
                and free[ur + vias[m, 1, 0], uc + vias[m, 1, 1]]
            ):
                continue
            v = vr * cols + vc
            nd = d + costs[m]
            if nd >= dist[v]:
                continue
            dist[v] = nd
            if size == cap:
                cap *= 2
                grown_d, grown_i = np.empty(cap), np.empty(cap, dtype=np.int64)
                grown_d[:size], grown_i[:size] = heap_d[:size], heap_i[:size]
                heap_d, heap_i = grown_d, grown_i
            k = size
            size += 1
            while k > 0:
                parent = (k - 1) // 2
                if heap_d[parent] <= nd:
                    break
                heap_d[k], heap_i[k] = heap_d[parent], heap_i[parent]
                k = parent
            heap_d[k], heap_i[k] = nd, v
    return dist.reshape(rows, cols)


class WorldMap:
    """A world's raster, the robot's free space, its components and cached distance fields.

    Build one per world and robot radius and query it many times: component look-ups are O(1),
    a geodesic costs one Dijkstra per distinct start (or goal) cell (``benchmarks/bench_world.py``
    times a cold and a warm query), and the last ``cache_size`` fields are kept.

    Accuracy of :meth:`geodesic`: a 16-neighbour grid path between cell centres through free
    cells, plus the two straight offsets from the query points to their cell centres. It is
    never shorter than the straight line, and exceeds the true shortest path of a disc of this
    radius by at most ~2.7 % plus about one cell where the path hugs a rounded corner.
    """

    def __init__(
        self,
        world: World | OccupancyGrid,
        robot_radius: float = ROBOT_RADIUS,
        *,
        resolution: float = RESOLUTION,
        cache_size: int = 32,
    ) -> None:
        if robot_radius < 0:
            raise ValueError(f"robot_radius must be >= 0, got {robot_radius}")
        if isinstance(world, World):
            self.world: World | None = world
            self.grid = plan_raster(world, resolution)
            self.name = world.name
        else:
            self.world, self.grid, self.name = None, world, "grid"
        self.robot_radius = float(robot_radius)
        self.clearance = clearance_map(self.grid)
        self.free = free_space(self.grid, self.robot_radius)
        self.labels, self.n_components = connected_components(self.free)
        self._free_c = np.ascontiguousarray(self.free)
        self._fields: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_size = cache_size
        self._ends: dict[float, tuple[np.ndarray, np.ndarray, float]] = {}

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    def cell(self, xy: Sequence[float] | np.ndarray) -> tuple[int, int] | None:
        """(row, col) of the cell containing ``xy``, or None outside the grid."""
        row, col = (int(v) for v in self.grid.world_to_cell(np.asarray(xy, dtype=float)))
        rows, cols = self.grid.shape
        return (row, col) if 0 <= row < rows and 0 <= col < cols else None

    def cell_center(self, cell: tuple[int, int]) -> np.ndarray:
        res, (ox, oy) = self.resolution, self.grid.origin
        return np.array([ox + (cell[1] + 0.5) * res, oy + (cell[0] + 0.5) * res])

    def component(self, xy: Sequence[float] | np.ndarray) -> int:
        """Component label of the point's cell; 0 when the robot cannot stand there."""
        cell = self.cell(xy)
        return 0 if cell is None else int(self.labels[cell])

    def is_free(self, xy: Sequence[float] | np.ndarray) -> bool:
        return self.component(xy) > 0

    def distance_field(self, xy: Sequence[float] | np.ndarray) -> np.ndarray:
        """Metres from the centre of ``xy``'s cell to every cell centre (inf: unreachable).

        Raises ValueError when the robot cannot stand at ``xy``.
        """
        cell = self.cell(xy)
        if cell is None or not self.free[cell]:
            raise ValueError(f"{tuple(xy)} is not in the robot's free space of {self.name!r}")
        return self._field(cell[0] * self.grid.shape[1] + cell[1])

    def task_ends(self, clearance: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The cells a start or goal may use: centres (k, 2) of the free cells with at least
        ``clearance`` m to any obstacle, their components, and how far apart two of them can
        be (the extent). Computed once per clearance (every episode start asks); read-only."""
        ends = self._ends.get(clearance)
        if ends is None:
            rows, cols = np.nonzero(self.free & (self.clearance >= clearance - 1e-9))
            res, (ox, oy) = self.resolution, self.grid.origin
            xy = np.stack([ox + (cols + 0.5) * res, oy + (rows + 0.5) * res], axis=1)
            labels = self.labels[rows, cols]
            extent = float(np.hypot(*(xy.max(axis=0) - xy.min(axis=0)))) if len(xy) else 0.0
            xy.flags.writeable = labels.flags.writeable = False
            ends = self._ends[clearance] = (xy, labels, extent)
        return ends

    def clear_cache(self) -> None:
        """Forget the cached distance fields (memory; timing a cold query)."""
        self._fields.clear()

    def _field(self, flat: int) -> np.ndarray:
        field = self._fields.get(flat)
        if field is None:
            cells = _dijkstra(self._free_c, flat, _MOVES, _VIAS, _COSTS)
            field = cells * self.resolution
            self._fields[flat] = field
            if len(self._fields) > self._cache_size:
                self._fields.popitem(last=False)
        else:
            self._fields.move_to_end(flat)
        return field

    def geodesic(self, a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float:
        """Shortest collision-free path length a -> b in metres; inf if either is not free or
        they are in different components."""
        ca, cb = self.cell(a), self.cell(b)
        if ca is None or cb is None or not self.free[ca] or not self.free[cb]:
            return math.inf
        if self.labels[ca] != self.labels[cb]:
            return math.inf
        cols = self.grid.shape[1]
        fa, fb = ca[0] * cols + ca[1], cb[0] * cols + cb[1]
        # Either endpoint's field gives the same (symmetric) answer: reuse a cached one.
        field, target = (self._field(fb), ca) if fb in self._fields else (self._field(fa), cb)
        offsets = np.linalg.norm(np.asarray(a, float) - self.cell_center(ca)) + np.linalg.norm(
            np.asarray(b, float) - self.cell_center(cb)
        )
        return float(field[target]) + float(offsets)


def geodesic_distance(
    world_or_grid: World | OccupancyGrid | WorldMap,
    a_xy: Sequence[float] | np.ndarray,
    b_xy: Sequence[float] | np.ndarray,
    robot_radius: float | None = None,
) -> float:
    """Shortest path length (m) for a disc robot from ``a_xy`` to ``b_xy``; ``math.inf`` if
    unreachable. See :class:`WorldMap` for accuracy; pass a WorldMap for repeated queries."""
    if isinstance(world_or_grid, WorldMap):
        if robot_radius is not None and abs(robot_radius - world_or_grid.robot_radius) > 1e-12:
            raise ValueError(
                f"robot_radius {robot_radius} differs from the WorldMap's "
                f"{world_or_grid.robot_radius}"
            )
        return world_or_grid.geodesic(a_xy, b_xy)
    radius = ROBOT_RADIUS if robot_radius is None else robot_radius
    return WorldMap(world_or_grid, radius).geodesic(a_xy, b_xy)


# --------------------------------------------------------------------------------------------
# Start/goal sampling


@dataclass(frozen=True)
class StartGoal:
    """One navigation task: start pose, goal, and both distances in metres."""

    start: tuple[float, float]
    yaw: float
    goal: tuple[float, float]
    euclidean: float
    geodesic: float


def sample_start_goal(
    world_map: WorldMap,
    rng: np.random.Generator,
    band: tuple[float, float] = (8.0, 10.0),
    n: int = 1,
    clearance: float | None = None,
    max_tries: int | None = None,
    geodesic: bool = True,
) -> list[StartGoal]:
    """``n`` start/goal pairs whose straight-line distance lies in ``band`` (the paper's bins).

    Both ends are cell centres with at least ``clearance`` metres to any obstacle (default: robot
    radius + 0.1 m) in the same component, so the goal is reachable; the start yaw is uniform.
    Raises ValueError naming the band and world when the band cannot be filled within
    ``max_tries`` start draws (default 200 + 50 n). ``geodesic=False`` leaves each pair's
    geodesic NaN: it costs a Dijkstra over the whole home, which a training env that
    does not report SPL does not need; the pairs are the same (it draws nothing).
    """
    lo, hi = (float(v) for v in band)
    if not 0.0 <= lo <= hi:
        raise ValueError(f"band must satisfy 0 <= low <= high, got {band}")
    clearance = world_map.robot_radius + 0.1 if clearance is None else float(clearance)
    if clearance < world_map.robot_radius:
        raise ValueError(
            f"clearance {clearance} m is less than the robot radius {world_map.robot_radius} m"
        )
    xy, labels, extent = world_map.task_ends(clearance)
    where = f"band {lo:g}-{hi:g} m in world {world_map.name!r}"
    if len(xy) == 0:
        raise ValueError(f"cannot fill {where}: no free cell has {clearance:.2f} m clearance")
    tries = max_tries if max_tries is not None else 200 + 50 * n
    out: list[StartGoal] = []
    budget = tries if extent >= lo else 0  # a band beyond the free space's extent is hopeless
    for _ in range(budget):
        if len(out) == n:
            break
        i = int(rng.integers(len(xy)))
        d = np.hypot(*(xy - xy[i]).T)
        options = np.flatnonzero((d >= lo) & (d <= hi) & (labels == labels[i]))
        if options.size == 0:
            continue
        j = int(options[rng.integers(options.size)])
        length = world_map.geodesic(xy[i], xy[j]) if geodesic else math.nan
        out.append(
            StartGoal(
                start=(float(xy[i, 0]), float(xy[i, 1])),
                yaw=float(rng.uniform(-math.pi, math.pi)),
                goal=(float(xy[j, 0]), float(xy[j, 1])),
                euclidean=float(d[j]),
                geodesic=length,
            )
        )
    if len(out) < n:
        raise ValueError(
            f"cannot fill {where}: found {len(out)} of {n} reachable start/goal pairs in "
            f"{tries} tries (free space with {clearance:.2f} m clearance spans at most "
            f"{extent:.1f} m)"
        )
    return out

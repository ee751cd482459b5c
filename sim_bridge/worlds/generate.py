"""Seeded procedural homes and the named worlds built from them.

A generated world is a home: a rectangle of outer walls split recursively into rooms by interior
walls, rooms joined by door gaps along a random spanning tree (plus a few loop doors), and
furniture placed so that it never blocks a door and never cuts a room in two for the robot
(:mod:`sim_bridge.worlds.furniture`).

Geometry is snapped to a 0.05 m lattice (wall faces, door jambs and furniture edges lie on cell
boundaries of the 0.05 m raster), so the raster is exact and a seed gives the same world on every
machine. The only randomness is ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sim_bridge.worlds.floorplan import Box, Room, World, rasterize
from sim_bridge.worlds.furniture import furnish
from sim_bridge.worlds.geometry import (
    EPS,
    LATTICE,
    OUTER_WALL_THICKNESS,
    WALL_HEIGHT,
    WALL_THICKNESS,
    Rect,
    box_from_rect,
    snap,
)
from sim_bridge.worlds.reachability import RESOLUTION, ROBOT_RADIUS, free_mask
from sim_bridge.worlds.scanned_map import scanned_world
from sim_bridge.worlds.splits import (
    NAMED_WORLDS,
    PROCGEN_TEST_WORLDS,
    SCAN_TEST_WORLDS,
    TEST_WORLDS,
    VAL_SCAN_WORLDS,
    VAL_WORLDS,
)

DOOR_WIDTHS = (0.80, 0.85, 0.90, 0.95, 1.00)
_DOOR_JAMB = 0.15  # min wall left between a door and a perpendicular wall's face
_DOOR_KEEPOUT_DEPTH = 1.0  # furniture-free depth in front of a door, each side
_DOOR_KEEPOUT_SIDE = 0.30  # ... and beyond each jamb, so the robot can turn into the door
_LOOP_DOOR_PROBABILITY = 0.25  # extra doors beyond the spanning tree make a few loops
MIN_ROOM_SIDE = 2.2

AREA_RANGE = (60.0, 160.0)  # free floor area of any generated home, m^2
_RANDOM_TARGET = (70.0, 145.0)  # target free area drawn for a plain seed
_RANDOM_ACCEPT = (62.0, 158.0)
_TARGET_TOLERANCE = 0.08  # relative, when a target area is asked for
_ASPECT = (1.25, 1.75)  # long/short side: homes are not square so 8-10 m pairs exist
_MAX_ATTEMPTS = 30


# --------------------------------------------------------------------------------------------
# Layout: recursive splitting into rooms, doors on a random spanning tree


@dataclass(frozen=True)
class _Wall:
    """An interior wall on a split line: along y at x=pos when vertical, else along x at y=pos."""

    vertical: bool
    pos: float
    lo: float
    hi: float


@dataclass(frozen=True)
class _Door:
    vertical: bool
    pos: float
    lo: float
    hi: float

    def _rect(self, across: float, extra_along: float) -> Rect:
        a0, a1 = self.lo - extra_along, self.hi + extra_along
        if self.vertical:
            return Rect(self.pos - across, a0, self.pos + across, a1)
        return Rect(a0, self.pos - across, a1, self.pos + across)

    def gap(self) -> Rect:
        return self._rect(WALL_THICKNESS / 2, 0.0)

    def keepout(self) -> Rect:
        """Where no furniture may stand: both sides of the door, a bit wider than the gap."""
        return self._rect(WALL_THICKNESS / 2 + _DOOR_KEEPOUT_DEPTH, _DOOR_KEEPOUT_SIDE)


def _split_axis(rng: np.random.Generator, cell: Rect, min_cell: float) -> bool:
    """True for a vertical split line. Split across the long side so rooms stay roomy."""
    can_v, can_h = cell.w >= 2 * min_cell, cell.h >= 2 * min_cell
    if can_v and (not can_h or cell.w > 1.2 * cell.h):
        return True
    if can_h and (not can_v or cell.h > 1.2 * cell.w):
        return False
    return bool(rng.random() < 0.5)


def _split_cells(
    rng: np.random.Generator, inner: Rect, n_rooms: int
) -> tuple[list[Rect], list[_Wall]] | None:
    """Split ``inner`` into ``n_rooms`` cells (edges on wall centre lines), or None if too small.

    Big cells are split first (weight area^1.5), at 35-65 % of their long side, never leaving a
    cell narrower than MIN_ROOM_SIDE plus a wall.
    """
    min_cell = MIN_ROOM_SIDE + WALL_THICKNESS
    cells, walls = [inner], []
    while len(cells) < n_rooms:
        splittable = [i for i, c in enumerate(cells) if max(c.w, c.h) >= 2 * min_cell]
        if not splittable:
            return None
        weights = np.array([cells[i].area for i in splittable]) ** 1.5
        i = splittable[int(rng.choice(len(splittable), p=weights / weights.sum()))]
        cell = cells.pop(i)
        vertical = _split_axis(rng, cell, min_cell)
        lo, hi = (cell.x0, cell.x1) if vertical else (cell.y0, cell.y1)
        pos = float(rng.uniform(lo + 0.35 * (hi - lo), lo + 0.65 * (hi - lo)))
        pos = snap(min(max(pos, lo + min_cell), hi - min_cell))
        if vertical:
            parts = [Rect(cell.x0, cell.y0, pos, cell.y1), Rect(pos, cell.y0, cell.x1, cell.y1)]
            walls.append(_Wall(True, pos, cell.y0, cell.y1))
        else:
            parts = [Rect(cell.x0, cell.y0, cell.x1, pos), Rect(cell.x0, pos, cell.x1, cell.y1)]
            walls.append(_Wall(False, pos, cell.x0, cell.x1))
        cells[i:i] = parts
    return cells, walls


def _shared_edges(cells: list[Rect]) -> list[tuple[int, int, _Wall]]:
    """Pairs of cells sharing enough wall for the widest door with jambs on both sides."""
    need = max(DOOR_WIDTHS) + 2 * (WALL_THICKNESS / 2 + _DOOR_JAMB)
    out = []
    for i, a in enumerate(cells):
        for j in range(i + 1, len(cells)):
            b = cells[j]
            for vertical in (True, False):
                if vertical:
                    touching = [p for p, q in ((a.x1, b.x0), (b.x1, a.x0)) if abs(p - q) < EPS]
                    lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                else:
                    touching = [p for p, q in ((a.y1, b.y0), (b.y1, a.y0)) if abs(p - q) < EPS]
                    lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                if touching and hi - lo >= need - EPS:
                    out.append((i, j, _Wall(vertical, touching[0], lo, hi)))
    return out


def _make_door(rng: np.random.Generator, edge: _Wall) -> _Door:
    width = float(rng.choice(DOOR_WIDTHS))
    margin = WALL_THICKNESS / 2 + _DOOR_JAMB
    first, last = edge.lo + margin, edge.hi - margin - width
    slots = max(0, round((last - first) / LATTICE))  # lattice positions, so jambs stay on it
    start = snap(first + LATTICE * int(rng.integers(slots + 1)))
    return _Door(edge.vertical, edge.pos, start, round(start + width, 6))


def _plan_doors(rng: np.random.Generator, cells: list[Rect]) -> list[_Door] | None:
    """One door per edge of a random spanning tree of the room adjacency graph, plus a few more.

    A spanning tree is what makes every room reachable; None if the rooms cannot all be joined.
    """
    edges = _shared_edges(cells)
    parent = list(range(len(cells)))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    chosen = []
    for k in rng.permutation(len(edges)):
        i, j, _ = edges[k]
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[ri] = rj
            chosen.append(int(k))
        elif rng.random() < _LOOP_DOOR_PROBABILITY:
            chosen.append(int(k))
    if len({root(k) for k in range(len(cells))}) > 1:
        return None
    return [_make_door(rng, edges[k][2]) for k in sorted(chosen)]


def _outer_wall_boxes(width: float, height: float) -> list[Box]:
    t = OUTER_WALL_THICKNESS
    rects = [
        Rect(0.0, 0.0, width, t),
        Rect(0.0, height - t, width, height),
        Rect(0.0, t, t, height - t),
        Rect(width - t, t, width, height - t),
    ]
    return [box_from_rect(r, "wall", WALL_HEIGHT) for r in rects]


def _interior_wall_boxes(walls: list[_Wall], doors: list[_Door]) -> list[Box]:
    """Each split wall as solid pieces between its door gaps."""
    boxes = []
    half = WALL_THICKNESS / 2
    for wall in walls:
        gaps = sorted(
            (d.lo, d.hi)
            for d in doors
            if d.vertical == wall.vertical
            and abs(d.pos - wall.pos) < EPS
            and wall.lo - EPS <= d.lo
            and d.hi <= wall.hi + EPS
        )
        start = wall.lo
        for g0, g1 in [*gaps, (wall.hi, wall.hi)]:
            if g0 - start > EPS:
                if wall.vertical:
                    rect = Rect(wall.pos - half, start, wall.pos + half, g0)
                else:
                    rect = Rect(start, wall.pos - half, g0, wall.pos + half)
                boxes.append(box_from_rect(rect, "wall", WALL_HEIGHT))
            start = g1
    return boxes


def _room_rect(cell: Rect, inner: Rect) -> Rect:
    """The cell shrunk to the inner faces of its interior walls (outer sides already are)."""
    half = WALL_THICKNESS / 2

    def inset(edge: float, boundary: float, sign: float) -> float:
        return edge if abs(edge - boundary) < EPS else round(edge + sign * half, 6)

    return Rect(
        inset(cell.x0, inner.x0, 1),
        inset(cell.y0, inner.y0, 1),
        inset(cell.x1, inner.x1, -1),
        inset(cell.y1, inner.y1, -1),
    )


# Room kinds by area rank (largest first); the smallest room of a home of 4+ rooms is a bath.
_ROOM_ORDER = (
    "living",
    "kitchen",
    "bedroom",
    "study",
    "bedroom",
    "dining",
    "bedroom",
    "storage",
    "hall",
    "bedroom",
    "storage",
    "hall",
)


def _room_kinds(n_rooms: int) -> list[str]:
    kinds = [_ROOM_ORDER[k % len(_ROOM_ORDER)] for k in range(n_rooms)]
    if n_rooms >= 4:
        kinds[-1] = "bath"
    return kinds


def _room_names(kinds: list[str]) -> list[str]:
    """Kinds made unique: 'bedroom 1', 'bedroom 2', ...; single kinds keep their bare name."""
    seen: dict[str, int] = {}
    names = []
    for kind in kinds:
        seen[kind] = seen.get(kind, 0) + 1
        names.append(kind if kinds.count(kind) == 1 else f"{kind} {seen[kind]}")
    return names


# --------------------------------------------------------------------------------------------
# Generation


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise TypeError(f"seed must be an integer, got {seed!r}")
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    return int(seed)


def _default_room_count(rng: np.random.Generator, target_area: float) -> int:
    """4-9 rooms of roughly 11-26 m^2 each."""
    lo = max(4, math.ceil(target_area / 26.0))
    hi = max(lo, min(9, math.floor(target_area / 11.0)))
    return int(rng.integers(lo, hi + 1))


def _plan_size(rng: np.random.Generator, inner_area: float) -> tuple[float, float]:
    """Outer size (multiples of 0.1 m, so the 0.05 m raster tiles it exactly)."""
    aspect = float(rng.uniform(*_ASPECT))
    long_side = math.sqrt(inner_area * aspect)
    short_side = inner_area / long_side
    pad = 2 * OUTER_WALL_THICKNESS
    width, height = snap(long_side + pad, 0.1), snap(short_side + pad, 0.1)
    return (width, height) if rng.random() < 0.7 else (height, width)


@dataclass(frozen=True)
class _Attempt:
    world: World
    area: float
    connected: bool


def _attempt(
    rng: np.random.Generator, seed: int, name: str, inner_area: float, n_rooms: int
) -> _Attempt | None:
    width, height = _plan_size(rng, inner_area)
    t = OUTER_WALL_THICKNESS
    inner = Rect(t, t, round(width - t, 6), round(height - t, 6))
    split = _split_cells(rng, inner, n_rooms)
    if split is None:
        return None
    cells, walls = split
    doors = _plan_doors(rng, cells)
    if doors is None:
        return None
    rooms = [_room_rect(c, inner) for c in cells]
    order = sorted(range(len(rooms)), key=lambda k: (-rooms[k].area, k))
    kinds = [""] * len(rooms)
    for kind, k in zip(_room_kinds(len(rooms)), order, strict=True):
        kinds[k] = kind
    structure = _outer_wall_boxes(width, height) + _interior_wall_boxes(walls, doors)
    size = (width, height)
    occupied = rasterize(World(name, seed, size, tuple(structure)), RESOLUTION).occupied
    furniture = furnish(rng, rooms, kinds, [d.keepout() for d in doors], occupied, size)
    world = World(
        name=name,
        seed=seed,
        size_m=size,
        boxes=tuple(structure + furniture),
        rooms=tuple(
            Room(r.x0, r.y0, r.x1, r.y1, label)
            for r, label in zip(rooms, _room_names(kinds), strict=True)
        ),
        meta={
            "generator": "pew-nav home v1",
            "doors": [
                [round(v, 6) for v in (g.x0, g.y0, g.x1, g.y1)] for g in (d.gap() for d in doors)
            ],
        },
    )
    free = free_mask(occupied, RESOLUTION, ROBOT_RADIUS)
    connected = ndimage.label(free)[1] == 1
    return _Attempt(world, float((~occupied).sum()) * RESOLUTION**2, connected)


def generate_world(
    seed: int,
    *,
    target_area: float | None = None,
    rooms: int | None = None,
    name: str | None = None,
) -> World:
    """A procedural home from ``seed`` alone (same seed, same ``to_json()``, byte for byte).

    Args:
        seed: non-negative integer; the only source of randomness.
        target_area: free floor area to aim for, m^2 (met within 8 %). Default: drawn from
            the seed in 70-145 m^2; any home then has 62-158 m^2 of free floor.
        rooms: exact room count. Default: 4-9, drawn from the seed to suit the area.
        name: world name. Default ``"seed-<seed>"``.

    The plan is redrawn (from the same generator, so still deterministic) until the area is in
    range and the robot's free space is one connected piece; each redraw rescales the plan by
    how far the last one missed the area.
    """
    seed = _check_seed(seed)
    if rooms is not None and not 1 <= rooms <= 12:
        raise ValueError(f"rooms must be in 1..12, got {rooms}")
    if target_area is not None and not 20.0 <= target_area <= 400.0:
        raise ValueError(f"target_area must be in 20..400 m^2, got {target_area}")
    rng = np.random.default_rng(seed)
    name = name or f"seed-{seed}"
    if target_area is None:
        target = float(rng.uniform(*_RANDOM_TARGET))
        accept = _RANDOM_ACCEPT
    else:
        target = float(target_area)
        accept = (target * (1 - _TARGET_TOLERANCE), target * (1 + _TARGET_TOLERANCE))
    n_rooms = rooms if rooms is not None else _default_room_count(rng, target)
    gross = 1.2  # inner plan area per m^2 of free floor; corrected after each try
    for _ in range(_MAX_ATTEMPTS):
        result = _attempt(rng, seed, name, target * gross, n_rooms)
        if result is None:  # too small to split into that many rooms: grow
            gross *= 1.1
            continue
        if result.connected and accept[0] <= result.area <= accept[1]:
            return result.world
        gross *= min(max(target / result.area, 0.85), 1.15)
    raise ValueError(
        f"could not generate a home for seed {seed} with {n_rooms} rooms and "
        f"~{target:.0f} m^2 in {_MAX_ATTEMPTS} attempts"
    )


def named_world(name: str) -> World:
    """One of the named worlds (``splits.NAMED_WORLDS``: the test worlds and the val and
    procgen-test suites)."""
    if name not in NAMED_WORLDS:
        raise ValueError(
            f"unknown named world {name!r}; known: {', '.join(TEST_WORLDS)}, "
            f"val-00..val-{len(VAL_WORLDS) - 1:02d}, "
            f"procgen-test-00..procgen-test-{len(PROCGEN_TEST_WORLDS) - 1:02d}, "
            f"val-scan-00..val-scan-{len(VAL_SCAN_WORLDS) - 1:02d}, "
            f"scan-test-00..scan-test-{len(SCAN_TEST_WORLDS) - 1:02d}"
        )
    spec = NAMED_WORLDS[name]
    plan = generate_world(spec.seed, target_area=spec.area_m2, rooms=spec.rooms, name=name)
    if spec.style == "scan":
        return scanned_world(plan, spec.seed, name=name)
    return plan

"""Worlds: seeded procedural homes, named held-out test worlds, ROS maps, reachability, pictures.

A generated world is a home: a rectangle of outer walls split recursively into rooms by interior
walls, rooms joined by door gaps along a random spanning tree (plus a few loop doors), and
furniture placed so that it never blocks a door and never cuts a room in two for the robot.
Everything is a :class:`~sim_bridge.floorplan.Box`, so pybullet, the rasterised grid and the
pictures agree on what is solid.

Geometry is snapped to a 0.05 m lattice (wall faces, door jambs and furniture edges lie on cell
boundaries of the 0.05 m raster), so the raster is exact and a seed gives the same world on every
machine. The only randomness is ``numpy.random.default_rng(seed)``.

Reachability works on the rasterised plan: :func:`free_space` marks cells where the robot's disc
clears every obstacle, components are 4-connected, and :func:`geodesic_distance` is a
16-neighbour Dijkstra (numba) over those cells whose steps never cut a corner, so graph
components and 4-connected components coincide. :class:`WorldMap` bundles all of it and caches
distance fields so thousands of queries cost one Dijkstra per distinct start.
"""

from __future__ import annotations

import math
import os
import re
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from scipy import ndimage

from pew_runtime.spec import RobotSpec
from sim_bridge.floorplan import Box, OccupancyGrid, Room, World, rasterize
from sim_bridge.splits import (
    NAMED_WORLDS,
    PROCGEN_TEST_WORLDS,
    TEST_WORLDS,
    VAL_WORLDS,
    name_split,
    seed_split,
)

RESOLUTION = 0.05  # m per cell of the reference raster (area, reachability, geodesics)
ROBOT_RADIUS = RobotSpec().body_radius
_LATTICE = 0.05  # every wall face, door jamb and furniture edge lies on this lattice
_EPS = 1e-6

WALL_THICKNESS = 0.10
OUTER_WALL_THICKNESS = 0.15
WALL_HEIGHT = 2.5
DOOR_WIDTHS = (0.80, 0.85, 0.90, 0.95, 1.00)
_DOOR_JAMB = 0.15  # min wall left between a door and a perpendicular wall's face
_DOOR_KEEPOUT_DEPTH = 1.0  # furniture-free depth in front of a door, each side
_DOOR_KEEPOUT_SIDE = 0.30  # ... and beyond each jamb, so the robot can turn into the door
_LOOP_DOOR_PROBABILITY = 0.25  # extra doors beyond the spanning tree make a few loops
MIN_ROOM_SIDE = 2.2
_PASSAGE = 0.6  # kept clear around each piece of furniture (>= robot diameter + margin)
_PIECE_TRIES = 12

AREA_RANGE = (60.0, 160.0)  # free floor area of any generated home, m^2
_RANDOM_TARGET = (70.0, 145.0)  # target free area drawn for a plain seed
_RANDOM_ACCEPT = (62.0, 158.0)
_TARGET_TOLERANCE = 0.08  # relative, when a target area is asked for
_ASPECT = (1.25, 1.75)  # long/short side: homes are not square so 8-10 m pairs exist
_MAX_ATTEMPTS = 30


COLORS: dict[str, tuple[float, float, float]] = {
    "wall": (0.82, 0.82, 0.82),  # light grey
    "unknown": (0.45, 0.45, 0.45),  # ROS map cells of unknown occupancy
    "table": (0.76, 0.56, 0.33),  # light oak
    "couch": (0.27, 0.40, 0.70),  # blue
    "shelf": (0.42, 0.27, 0.16),  # dark walnut
    "bed": (0.86, 0.52, 0.62),  # pink
    "box": (0.90, 0.76, 0.42),  # cardboard
    "pillar": (0.45, 0.50, 0.58),  # slate
}
STRUCTURE_KINDS = frozenset({"wall", "unknown"})  # not counted as obstacles by describe()


# --------------------------------------------------------------------------------------------
# Geometry helpers


def _snap(value: float, step: float = _LATTICE) -> float:
    """Nearest lattice point, rounded so the JSON carries no float noise."""
    return round(round(value / step) * step, 6)


def _snap_down(value: float, step: float = _LATTICE) -> float:
    """Lattice point at or below ``value`` (a random offset never overshoots its range)."""
    return round(math.floor(value / step + 1e-9) * step, 6)


@dataclass(frozen=True)
class _Rect:
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def w(self) -> float:
        return self.x1 - self.x0

    @property
    def h(self) -> float:
        return self.y1 - self.y0

    @property
    def area(self) -> float:
        return self.w * self.h

    def expand(self, d: float) -> _Rect:
        return _Rect(self.x0 - d, self.y0 - d, self.x1 + d, self.y1 + d)

    def overlaps(self, other: _Rect) -> bool:
        """Positive-area intersection (touching edges do not count)."""
        return (
            self.x0 < other.x1 - _EPS
            and other.x0 < self.x1 - _EPS
            and self.y0 < other.y1 - _EPS
            and other.y0 < self.y1 - _EPS
        )

    def within(self, other: _Rect) -> bool:
        return (
            self.x0 >= other.x0 - _EPS
            and self.y0 >= other.y0 - _EPS
            and self.x1 <= other.x1 + _EPS
            and self.y1 <= other.y1 + _EPS
        )


def _box_from_rect(rect: _Rect, kind: str, height: float, yaw: float = 0.0) -> Box:
    return Box(
        cx=round((rect.x0 + rect.x1) / 2, 6),
        cy=round((rect.y0 + rect.y1) / 2, 6),
        hx=round(rect.w / 2, 6),
        hy=round(rect.h / 2, 6),
        yaw=round(yaw, 6),
        height=round(height, 6),
        color=COLORS[kind],
        kind=kind,
    )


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

    def _rect(self, across: float, extra_along: float) -> _Rect:
        a0, a1 = self.lo - extra_along, self.hi + extra_along
        if self.vertical:
            return _Rect(self.pos - across, a0, self.pos + across, a1)
        return _Rect(a0, self.pos - across, a1, self.pos + across)

    def gap(self) -> _Rect:
        return self._rect(WALL_THICKNESS / 2, 0.0)

    def keepout(self) -> _Rect:
        """Where no furniture may stand: both sides of the door, a bit wider than the gap."""
        return self._rect(WALL_THICKNESS / 2 + _DOOR_KEEPOUT_DEPTH, _DOOR_KEEPOUT_SIDE)


def _split_axis(rng: np.random.Generator, cell: _Rect, min_cell: float) -> bool:
    """True for a vertical split line. Split across the long side so rooms stay roomy."""
    can_v, can_h = cell.w >= 2 * min_cell, cell.h >= 2 * min_cell
    if can_v and (not can_h or cell.w > 1.2 * cell.h):
        return True
    if can_h and (not can_v or cell.h > 1.2 * cell.w):
        return False
    return bool(rng.random() < 0.5)


def _split_cells(
    rng: np.random.Generator, inner: _Rect, n_rooms: int
) -> tuple[list[_Rect], list[_Wall]] | None:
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
        pos = _snap(min(max(pos, lo + min_cell), hi - min_cell))
        if vertical:
            parts = [_Rect(cell.x0, cell.y0, pos, cell.y1), _Rect(pos, cell.y0, cell.x1, cell.y1)]
            walls.append(_Wall(True, pos, cell.y0, cell.y1))
        else:
            parts = [_Rect(cell.x0, cell.y0, cell.x1, pos), _Rect(cell.x0, pos, cell.x1, cell.y1)]
            walls.append(_Wall(False, pos, cell.x0, cell.x1))
        cells[i:i] = parts
    return cells, walls


def _shared_edges(cells: list[_Rect]) -> list[tuple[int, int, _Wall]]:
    """Pairs of cells sharing enough wall for the widest door with jambs on both sides."""
    need = max(DOOR_WIDTHS) + 2 * (WALL_THICKNESS / 2 + _DOOR_JAMB)
    out = []
    for i, a in enumerate(cells):
        for j in range(i + 1, len(cells)):
            b = cells[j]
            for vertical in (True, False):
                if vertical:
                    touching = [p for p, q in ((a.x1, b.x0), (b.x1, a.x0)) if abs(p - q) < _EPS]
                    lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                else:
                    touching = [p for p, q in ((a.y1, b.y0), (b.y1, a.y0)) if abs(p - q) < _EPS]
                    lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                if touching and hi - lo >= need - _EPS:
                    out.append((i, j, _Wall(vertical, touching[0], lo, hi)))
    return out


def _make_door(rng: np.random.Generator, edge: _Wall) -> _Door:
    width = float(rng.choice(DOOR_WIDTHS))
    margin = WALL_THICKNESS / 2 + _DOOR_JAMB
    first, last = edge.lo + margin, edge.hi - margin - width
    slots = max(0, round((last - first) / _LATTICE))  # lattice positions, so jambs stay on it
    start = _snap(first + _LATTICE * int(rng.integers(slots + 1)))
    return _Door(edge.vertical, edge.pos, start, round(start + width, 6))


def _plan_doors(rng: np.random.Generator, cells: list[_Rect]) -> list[_Door] | None:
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
        _Rect(0.0, 0.0, width, t),
        _Rect(0.0, height - t, width, height),
        _Rect(0.0, t, t, height - t),
        _Rect(width - t, t, width, height - t),
    ]
    return [_box_from_rect(r, "wall", WALL_HEIGHT) for r in rects]


def _interior_wall_boxes(walls: list[_Wall], doors: list[_Door]) -> list[Box]:
    """Each split wall as solid pieces between its door gaps."""
    boxes = []
    half = WALL_THICKNESS / 2
    for wall in walls:
        gaps = sorted(
            (d.lo, d.hi)
            for d in doors
            if d.vertical == wall.vertical
            and abs(d.pos - wall.pos) < _EPS
            and wall.lo - _EPS <= d.lo
            and d.hi <= wall.hi + _EPS
        )
        start = wall.lo
        for g0, g1 in [*gaps, (wall.hi, wall.hi)]:
            if g0 - start > _EPS:
                if wall.vertical:
                    rect = _Rect(wall.pos - half, start, wall.pos + half, g0)
                else:
                    rect = _Rect(start, wall.pos - half, g0, wall.pos + half)
                boxes.append(_box_from_rect(rect, "wall", WALL_HEIGHT))
            start = g1
    return boxes


def _room_rect(cell: _Rect, inner: _Rect) -> _Rect:
    """The cell shrunk to the inner faces of its interior walls (outer sides already are)."""
    half = WALL_THICKNESS / 2

    def inset(edge: float, boundary: float, sign: float) -> float:
        return edge if abs(edge - boundary) < _EPS else round(edge + sign * half, 6)

    return _Rect(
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
# Furniture


@dataclass(frozen=True)
class _Recipe:
    kind: str
    length: tuple[float, float]  # long side, m
    depth: tuple[float, float]  # short side, m (ignored when square)
    height: tuple[float, float]  # all above the lidar plane (0.25 m): the lidar sees them
    place: str  # "wall": long side on a wall, "head": short side on a wall, "free": free-standing
    square: bool = False
    may_turn: bool = False  # free-standing and allowed a random yaw


_RECIPES = {
    "couch": _Recipe("couch", (1.6, 2.2), (0.8, 0.95), (0.8, 0.9), "wall"),
    "long_table": _Recipe("table", (1.6, 2.4), (0.8, 1.0), (0.75, 0.75), "free"),
    "desk": _Recipe("table", (1.0, 1.4), (0.6, 0.7), (0.75, 0.75), "wall"),
    "shelf": _Recipe("shelf", (0.8, 1.6), (0.3, 0.45), (1.6, 2.0), "wall"),
    "bed": _Recipe("bed", (1.9, 2.1), (0.9, 1.6), (0.5, 0.6), "head"),
    "box": _Recipe("box", (0.3, 0.6), (0.3, 0.6), (0.4, 0.8), "free", may_turn=True),
    "wall_box": _Recipe("box", (0.4, 0.8), (0.3, 0.6), (0.4, 0.9), "wall"),
    "pillar": _Recipe("pillar", (0.3, 0.4), (0.3, 0.4), (WALL_HEIGHT,) * 2, "free", square=True),
}

# Room kind -> (recipe, min count, max count), biggest pieces first so they find room.
_ROOM_CONTENTS: dict[str, tuple[tuple[str, int, int], ...]] = {
    "living": (("couch", 1, 2), ("long_table", 0, 1), ("shelf", 1, 2)),
    "kitchen": (("long_table", 1, 1), ("shelf", 2, 3)),
    "bedroom": (("bed", 1, 1), ("shelf", 1, 2), ("desk", 0, 1)),
    "study": (("desk", 1, 2), ("shelf", 1, 3)),
    "dining": (("long_table", 1, 1), ("shelf", 0, 1), ("pillar", 0, 1)),
    "storage": (("shelf", 1, 3),),
    "hall": (("shelf", 0, 1), ("pillar", 0, 1)),
    "bath": (("shelf", 1, 1),),
}
_PILLAR_MIN_ROOM_AREA = 16.0  # big living rooms may get structural pillars
_CLUTTER_AREA = 8.0  # up to one loose box (free-standing or against a wall) per this many m^2


def _room_shopping_list(rng: np.random.Generator, kind: str, room: _Rect) -> list[_Recipe]:
    items = list(_ROOM_CONTENTS[kind])
    if kind == "living" and room.area >= _PILLAR_MIN_ROOM_AREA:
        items.append(("pillar", 0, 2))
    clutter = 1 + int(room.area // _CLUTTER_AREA)
    items += [("box", 0, clutter), ("wall_box", 0, clutter)]
    out = []
    for name, lo, hi in items:
        out += [_RECIPES[name]] * int(rng.integers(lo, hi + 1))
    return out


def _wall_footprint(
    rng: np.random.Generator, room: _Rect, along: float, across: float
) -> _Rect | None:
    """A rectangle flush against a random wall of the room, leaving a passage in front of it."""
    side = int(rng.integers(4))  # 0 south, 1 north, 2 west, 3 east
    wall_len, room_depth = (room.w, room.h) if side < 2 else (room.h, room.w)
    if along > wall_len + _EPS or across > room_depth - _PASSAGE - 0.2:
        return None
    offset = _snap_down(float(rng.uniform(0.0, wall_len - along)))
    if side < 2:
        x0 = room.x0 + offset
        y0 = room.y0 if side == 0 else room.y1 - across
        return _Rect(x0, y0, x0 + along, y0 + across)
    y0 = room.y0 + offset
    x0 = room.x0 if side == 2 else room.x1 - across
    return _Rect(x0, y0, x0 + across, y0 + along)


def _free_footprint(rng: np.random.Generator, room: _Rect, sx: float, sy: float) -> _Rect | None:
    """A rectangle standing free with a passage all round it inside the room."""
    span_x, span_y = room.w - 2 * _PASSAGE - sx, room.h - 2 * _PASSAGE - sy
    if span_x < 0 or span_y < 0:
        return None
    x0 = room.x0 + _PASSAGE + _snap_down(float(rng.uniform(0.0, span_x)))
    y0 = room.y0 + _PASSAGE + _snap_down(float(rng.uniform(0.0, span_y)))
    return _Rect(x0, y0, x0 + sx, y0 + sy)


def _propose_piece(
    rng: np.random.Generator, recipe: _Recipe, room: _Rect
) -> tuple[Box, _Rect] | None:
    """One random pose for a recipe: the box and the axis-aligned rectangle it covers."""
    length = _snap(float(rng.uniform(*recipe.length)), 0.1)
    depth = length if recipe.square else _snap(float(rng.uniform(*recipe.depth)), 0.1)
    height = float(rng.uniform(*recipe.height))
    if recipe.place == "free":
        turn = recipe.may_turn and rng.random() < 0.5
        yaw = float(rng.uniform(0.0, math.pi / 2)) if turn else 0.0
        sx, sy = (length, depth) if rng.random() < 0.5 else (depth, length)
        # A turned box covers a wider axis-aligned rectangle; place that, keep the box centred.
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        ax, ay = c * sx + s * sy, s * sx + c * sy
        outer = _free_footprint(rng, room, _snap(ax + 0.05, 0.1), _snap(ay + 0.05, 0.1))
        if outer is None:
            return None
        inner = _Rect(
            (outer.x0 + outer.x1 - sx) / 2,
            (outer.y0 + outer.y1 - sy) / 2,
            (outer.x0 + outer.x1 + sx) / 2,
            (outer.y0 + outer.y1 + sy) / 2,
        )
        return _box_from_rect(inner, recipe.kind, height, yaw), outer
    along, across = (length, depth) if recipe.place == "wall" else (depth, length)
    rect = _wall_footprint(rng, room, along, across)
    if rect is None:
        return None
    return _box_from_rect(rect, recipe.kind, height), rect


def _cell_slice(rect: _Rect, shape: tuple[int, int], res: float) -> tuple[slice, slice]:
    """Rows/cols of the cells whose centres lie inside ``rect`` (clipped to the grid)."""
    c0, c1 = (max(0, min(shape[1], round(v / res))) for v in (rect.x0, rect.x1))
    r0, r1 = (max(0, min(shape[0], round(v / res))) for v in (rect.y0, rect.y1))
    return slice(r0, r1), slice(c0, c1)


def _room_stays_connected(occupied: np.ndarray, room: _Rect, res: float) -> bool:
    """Is the robot's free space inside ``room`` still one 4-connected piece?

    Works on a crop around the room whose margin exceeds the robot radius, padded as free, so the
    free/blocked status of every cell in the room and its door gaps is the same as on the whole
    grid. Rooms meet only at doors, doors keep a furniture-free zone on both sides, so every room
    being one piece means the whole home is one piece.
    """
    margin = ROBOT_RADIUS + 3 * res
    rows, cols = _cell_slice(room.expand(margin), occupied.shape, res)
    crop = occupied[rows, cols]
    free = _free_mask(crop, res, ROBOT_RADIUS, pad_free=True)
    labels, _ = ndimage.label(free)
    in_rows, in_cols = _cell_slice(room, occupied.shape, res)
    inside = labels[
        in_rows.start - rows.start : in_rows.stop - rows.start,
        in_cols.start - cols.start : in_cols.stop - cols.start,
    ]
    return len(np.unique(inside[inside > 0])) == 1


def _furnish(
    rng: np.random.Generator,
    rooms: list[_Rect],
    kinds: list[str],
    doors: list[_Door],
    occupied: np.ndarray,
    size: tuple[float, float],
) -> list[Box]:
    """Place each room's furniture; ``occupied`` (the walls' raster) is updated in place."""
    keepouts = [d.keepout() for d in doors]
    taken: list[_Rect] = []
    boxes = []
    for room, kind in zip(rooms, kinds, strict=True):
        for recipe in _room_shopping_list(rng, kind, room):
            for _ in range(_PIECE_TRIES):
                proposal = _propose_piece(rng, recipe, room)
                if proposal is None:
                    continue
                box, rect = proposal
                if any(rect.overlaps(k) for k in keepouts) or any(
                    rect.expand(_PASSAGE).overlaps(t) for t in taken
                ):
                    continue
                mask = rasterize(World("piece", None, size, (box,)), RESOLUTION).occupied
                trial = occupied | mask
                if not _room_stays_connected(trial, room, RESOLUTION):
                    continue
                occupied |= mask
                taken.append(rect)
                boxes.append(box)
                break
    return boxes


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
    width, height = _snap(long_side + pad, 0.1), _snap(short_side + pad, 0.1)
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
    inner = _Rect(t, t, round(width - t, 6), round(height - t, 6))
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
    furniture = _furnish(rng, rooms, kinds, doors, occupied, size)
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
    free = _free_mask(occupied, RESOLUTION, ROBOT_RADIUS)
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
            f"procgen-test-00..procgen-test-{len(PROCGEN_TEST_WORLDS) - 1:02d}"
        )
    spec = NAMED_WORLDS[name]
    return generate_world(spec.seed, target_area=spec.area_m2, rooms=spec.rooms, name=name)


def load_world(name_or_seed: str | int | os.PathLike[str]) -> World:
    """A world by name (``"test-a"``, ``"val-03"``, ``"procgen-test-12"``), seed (``123``,
    ``"123"``, ``"seed-123"``) or the path of a ROS ``map_server`` YAML file."""
    if isinstance(name_or_seed, int | np.integer) and not isinstance(name_or_seed, bool):
        return generate_world(int(name_or_seed))
    text = os.fspath(name_or_seed)
    if text in NAMED_WORLDS:
        return named_world(text)
    match = re.fullmatch(r"(?:seed-)?(\d+)", text.strip())
    if match:
        return generate_world(int(match.group(1)))
    if text.lower().endswith((".yaml", ".yml")):
        return load_ros_map(text)
    raise ValueError(
        f"unknown world {text!r}: expected a named world ({', '.join(TEST_WORLDS)}, val-NN, "
        "procgen-test-NN), a non-negative integer seed, or the path of a ROS map .yaml"
    )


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


def _free_mask(
    occupied: np.ndarray, res: float, radius: float, *, pad_free: bool = False
) -> np.ndarray:
    return ~occupied & (_clearance(occupied, res, pad_free=pad_free) >= radius - 1e-9)


def free_space(grid: OccupancyGrid, robot_radius: float = ROBOT_RADIUS) -> np.ndarray:
    """Cells where a disc of ``robot_radius`` centred on the cell touches no obstacle."""
    return _free_mask(grid.occupied, grid.resolution, robot_radius)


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
    a geodesic costs one Dijkstra per distinct start (or goal) cell, ~10-30 ms for a home, and
    the last ``cache_size`` fields are kept.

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
) -> list[StartGoal]:
    """``n`` start/goal pairs whose straight-line distance lies in ``band`` (the paper's bins).

    Both ends are cell centres with at least ``clearance`` metres to any obstacle (default: robot
    radius + 0.1 m) in the same component, so the goal is reachable; the start yaw is uniform.
    Raises ValueError naming the band and world when the band cannot be filled within
    ``max_tries`` start draws (default 200 + 50 n).
    """
    lo, hi = (float(v) for v in band)
    if not 0.0 <= lo <= hi:
        raise ValueError(f"band must satisfy 0 <= low <= high, got {band}")
    clearance = world_map.robot_radius + 0.1 if clearance is None else float(clearance)
    if clearance < world_map.robot_radius:
        raise ValueError(
            f"clearance {clearance} m is less than the robot radius {world_map.robot_radius} m"
        )
    rows, cols = np.nonzero(world_map.free & (world_map.clearance >= clearance - 1e-9))
    where = f"band {lo:g}-{hi:g} m in world {world_map.name!r}"
    if rows.size == 0:
        raise ValueError(f"cannot fill {where}: no free cell has {clearance:.2f} m clearance")
    res, (ox, oy) = world_map.resolution, world_map.grid.origin
    xy = np.stack([ox + (cols + 0.5) * res, oy + (rows + 0.5) * res], axis=1)
    labels = world_map.labels[rows, cols]
    extent = float(np.hypot(*(xy.max(axis=0) - xy.min(axis=0))))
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
        geodesic = world_map.geodesic(xy[i], xy[j])
        out.append(
            StartGoal(
                start=(float(xy[i, 0]), float(xy[i, 1])),
                yaw=float(rng.uniform(-math.pi, math.pi)),
                goal=(float(xy[j, 0]), float(xy[j, 1])),
                euclidean=float(d[j]),
                geodesic=geodesic,
            )
        )
    if len(out) < n:
        raise ValueError(
            f"cannot fill {where}: found {len(out)} of {n} reachable start/goal pairs in "
            f"{tries} tries (free space with {clearance:.2f} m clearance spans at most "
            f"{extent:.1f} m)"
        )
    return out


# --------------------------------------------------------------------------------------------
# ROS map_server maps


def _yaml_value(text: str) -> Any:
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        return [float(v) for v in text[1:-1].split(",") if v.strip()]
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def _parse_map_yaml(text: str, path: Path) -> dict[str, Any]:
    """The flat ``key: value`` subset of YAML that map_server writes (no PyYAML needed)."""
    out: dict[str, Any] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = re.sub(r"(^|\s)#.*$", "", raw).strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise ValueError(f"{path}:{lineno}: expected 'key: value', got {raw!r}")
        out[key.strip()] = _yaml_value(value)
    missing = [k for k in ("image", "resolution", "origin") if k not in out]
    if missing:
        raise ValueError(f"{path}: ROS map YAML lacks {', '.join(missing)}")
    return out


def _read_pgm(path: Path) -> np.ndarray:
    """A P5 (binary) or P2 (ASCII) PGM as floats in [0, 1], row 0 at the top."""
    data = path.read_bytes()
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise ValueError(f"{path}: not a PGM (magic {magic!r})")
    tokens: list[int] = []
    pos = 2
    while len(tokens) < 3:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos)
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        tokens.append(int(data[pos:end]))
        pos = end
    width, height, maxval = tokens
    if magic == b"P5":
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        pixels = np.frombuffer(data, dtype=dtype, count=width * height, offset=pos + 1)
    else:
        pixels = np.array(data[pos:].split()[: width * height], dtype=np.int64)
    if pixels.size != width * height:
        raise ValueError(f"{path}: expected {width * height} pixels, found {pixels.size}")
    return pixels.reshape(height, width).astype(np.float64) / maxval


def _read_image(path: Path) -> np.ndarray:
    """Grey levels in [0, 1], row 0 at the top; colour images are averaged like map_server."""
    if path.suffix.lower() == ".pgm":
        return _read_pgm(path)
    from PIL import Image

    with Image.open(path) as image:
        rgb = np.asarray(image.convert("RGB"), dtype=np.float64)
    return rgb.mean(axis=2) / 255.0


def _row_runs(row: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], row.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, ends, strict=True))


def merge_cells(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover a boolean mask with disjoint rectangles ``(r0, r1, c0, c1)`` (ends exclusive).

    Runs of set cells in each row are stacked while the next row has the very same run, which
    turns walls and blocks into a few long boxes instead of one box per cell.
    """
    rects = []
    open_runs: dict[tuple[int, int], int] = {}
    for r in range(mask.shape[0] + 1):
        runs = _row_runs(mask[r]) if r < mask.shape[0] else []
        current = set(runs)
        for run in [k for k in open_runs if k not in current]:
            rects.append((open_runs.pop(run), r, *run))
        for run in runs:
            open_runs.setdefault(run, r)
    return sorted(rects)


def _boxes_from_mask(mask: np.ndarray, res: float, kind: str) -> list[Box]:
    return [
        _box_from_rect(_Rect(c0 * res, r0 * res, c1 * res, r1 * res), kind, WALL_HEIGHT)
        for r0, r1, c0, c1 in merge_cells(mask)
    ]


def load_ros_map(yaml_path: str | os.PathLike[str]) -> World:
    """A ROS ``map_server`` map (YAML + PGM/PNG) as a World of boxes.

    Occupied cells become ``"wall"`` boxes, unknown cells ``"unknown"`` boxes (the robot must
    not plan through them either), merged into rectangles. The world frame puts the map's
    lower-left corner at (0, 0): ``ros_xy = world_xy + meta["ros_origin"][:2]`` (the origin yaw
    is recorded but, as in most ROS tools, not applied). Only ``mode: trinary`` is supported.
    """
    path = Path(yaml_path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read ROS map {path}: {exc.strerror}") from exc
    cfg = _parse_map_yaml(text, path)
    mode = cfg.get("mode", "trinary")
    if mode != "trinary":
        raise ValueError(f"{path}: only 'mode: trinary' maps are supported, got {mode!r}")
    res = float(cfg["resolution"])
    origin = [float(v) for v in cfg["origin"]] + [0.0] * (3 - len(cfg["origin"]))
    image_path = Path(cfg["image"])
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    grey = _read_image(image_path)
    negate = bool(int(cfg.get("negate", 0)))
    occupied_thresh = float(cfg.get("occupied_thresh", 0.65))
    free_thresh = float(cfg.get("free_thresh", 0.196))
    p_occupied = grey if negate else 1.0 - grey
    image_occupied = p_occupied > occupied_thresh
    image_unknown = ~image_occupied & ~(p_occupied < free_thresh)
    occupied, unknown = image_occupied[::-1], image_unknown[::-1]  # image row 0 is the top
    rows, cols = occupied.shape
    boxes = _boxes_from_mask(occupied, res, "wall") + _boxes_from_mask(unknown, res, "unknown")
    return World(
        name=path.stem,
        seed=None,
        size_m=(round(cols * res, 9), round(rows * res, 9)),
        boxes=tuple(boxes),
        meta={
            "source": "ros_map",
            "yaml": str(path),
            "image": str(image_path),
            "resolution": res,
            "ros_origin": origin[:3],
            "negate": negate,
            "occupied_thresh": occupied_thresh,
            "free_thresh": free_thresh,
        },
    )


# --------------------------------------------------------------------------------------------
# Description and pictures


def world_split(world: World) -> str:
    """'train', 'val' or 'test' (``sim_bridge.splits``), 'other' for maps and stray seeds."""
    named = name_split(world.name)
    if named is not None:
        return named
    if world.seed is not None and world.meta.get("generator"):
        return seed_split(world.seed)
    return "other"


def describe(world: World) -> dict[str, Any]:
    """A JSON-ready summary: name, seed, split, area_m2, rooms, size_m, obstacle counts."""
    by_kind: dict[str, int] = {}
    for box in world.boxes:
        if box.kind not in STRUCTURE_KINDS:
            by_kind[box.kind] = by_kind.get(box.kind, 0) + 1
    return {
        "name": world.name,
        "seed": world.seed,
        "split": world_split(world),
        "area_m2": round(area_m2(world), 2),
        "rooms": len(world.rooms),
        "room_names": [r.name for r in world.rooms],
        "size_m": [float(v) for v in world.size_m],
        "boxes": len(world.boxes),
        "obstacles": sum(by_kind.values()),
        "obstacles_by_kind": dict(sorted(by_kind.items())),
    }


def _trajectory_parts(item: Any) -> tuple[np.ndarray, str, Any]:
    """An overlay path as (xy, label, colour): an (N, 2) array, or (xy, label[, colour])."""
    if isinstance(item, tuple) and len(item) in (2, 3) and isinstance(item[1], str):
        return np.asarray(item[0], dtype=float), item[1], item[2] if len(item) == 3 else None
    return np.asarray(item, dtype=float), "", None


def _point_parts(item: Sequence[Any]) -> tuple[float, float, str, Any]:
    """An overlay point as (x, y, label, colour) from (x, y[, label[, colour]])."""
    x, y, *rest = item
    label = rest[0] if rest else ""
    return float(x), float(y), label, rest[1] if len(rest) > 1 else None


def plot_world(
    world: World,
    ax: Any,
    *,
    trajectories: Sequence[Any] | None = None,
    points: Sequence[Sequence[Any]] | None = None,
    room_labels: bool = True,
) -> Any:
    """Draw the plan onto matplotlib axes ``ax`` (boxes in their colours, rooms outlined and
    labelled, 1 m grid and scale bar) plus optional overlays; returns ``ax``.

    trajectories: each an (N, 2) array of xy, or ``(xy, label)`` / ``(xy, label, colour)``.
    points: each ``(x, y)``, ``(x, y, label)`` or ``(x, y, label, colour)``.
    """
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Patch, Polygon, Rectangle
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    width, height = world.size_m
    ax.add_patch(Rectangle((0, 0), width, height, facecolor=(0.98, 0.97, 0.94), zorder=0))
    patches = [Polygon(b.corners(), closed=True) for b in world.boxes]
    faces = [b.color for b in world.boxes]
    edges = [tuple(0.6 * c for c in b.color) for b in world.boxes]
    ax.add_collection(
        PatchCollection(patches, facecolors=faces, edgecolors=edges, linewidths=0.5, zorder=2)
    )
    for room in world.rooms if room_labels else ():
        ax.add_patch(
            Rectangle(
                (room.x0, room.y0),
                room.x1 - room.x0,
                room.y1 - room.y0,
                fill=False,
                linestyle=":",
                linewidth=0.8,
                edgecolor=(0.5, 0.5, 0.5),
                zorder=1,
            )
        )
        ax.text(
            (room.x0 + room.x1) / 2,
            (room.y0 + room.y1) / 2,
            f"{room.name}\n{room.area:.1f} m²",
            ha="center",
            va="center",
            fontsize=7,
            color=(0.3, 0.3, 0.3),
            zorder=3,
        )
    for item in trajectories or ():
        xy, label, colour = _trajectory_parts(item)
        ax.plot(xy[:, 0], xy[:, 1], "-", linewidth=1.5, color=colour, label=label or None, zorder=4)
    for item in points or ():
        x, y, label, colour = _point_parts(item)
        ax.plot([x], [y], "o", markersize=6, color=colour, label=label or None, zorder=5)
    kinds = sorted({b.kind for b in world.boxes if b.kind in COLORS})
    handles = [Patch(facecolor=COLORS[k], edgecolor="0.4", label=k) for k in kinds]
    handles += ax.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    scale_bar = AnchoredSizeBar(
        ax.transData,
        1.0,
        "1 m",
        "lower left",
        pad=0.1,
        frameon=False,
        size_vertical=0.08,
        bbox_to_anchor=(1.02, 0.0),
        bbox_transform=ax.transAxes,
    )
    ax.add_artist(scale_bar)
    ax.set_xlim(-0.2, width + 0.2)
    ax.set_ylim(-0.2, height + 0.2)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(0, width + 1e-9, 1.0), minor=True)
    ax.set_yticks(np.arange(0, height + 1e-9, 1.0), minor=True)
    ax.grid(which="minor", color=(0.9, 0.9, 0.9), linewidth=0.4)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return ax


def draw_world(
    world: World,
    path_png: str | os.PathLike[str],
    *,
    trajectories: Sequence[Any] | None = None,
    points: Sequence[Sequence[Any]] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Write a PNG of the plan (see :func:`plot_world` for the overlays); returns its path.

    Uses a bare Agg ``Figure`` rather than pyplot, so it never touches global backend state.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    width, height = world.size_m
    inch_per_m = min(0.6, 14.0 / max(width, height))  # homes at 0.6 in/m, big maps capped
    fig = Figure(figsize=(2.5 + inch_per_m * width, 0.9 + inch_per_m * height))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    plot_world(world, ax, trajectories=trajectories, points=points)
    if title is None:
        title = (
            f"{world.name}: {area_m2(world):.1f} m² free floor, {len(world.rooms)} rooms, "
            f"{width:g} x {height:g} m"
        )
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out = Path(path_png)
    fig.savefig(out, format="png", dpi=dpi)
    return out

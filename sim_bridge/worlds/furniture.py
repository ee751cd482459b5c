"""Furniture for generated homes: what each room kind holds and where a piece may stand.

A piece never blocks a door (each door keeps a furniture-free zone on both sides), keeps a
passage round itself, and is refused when it would cut its room in two for the robot, so a home
whose rooms are each one piece of free space stays one piece as a whole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from sim_bridge.worlds.floorplan import Box, World, rasterize
from sim_bridge.worlds.geometry import EPS, WALL_HEIGHT, Rect, box_from_rect, snap, snap_down
from sim_bridge.worlds.reachability import RESOLUTION, ROBOT_RADIUS, free_mask

_PASSAGE = 0.6  # kept clear around each piece of furniture (>= robot diameter + margin)
_PIECE_TRIES = 12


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


def _room_shopping_list(rng: np.random.Generator, kind: str, room: Rect) -> list[_Recipe]:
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
    rng: np.random.Generator, room: Rect, along: float, across: float
) -> Rect | None:
    """A rectangle flush against a random wall of the room, leaving a passage in front of it."""
    side = int(rng.integers(4))  # 0 south, 1 north, 2 west, 3 east
    wall_len, room_depth = (room.w, room.h) if side < 2 else (room.h, room.w)
    if along > wall_len + EPS or across > room_depth - _PASSAGE - 0.2:
        return None
    offset = snap_down(float(rng.uniform(0.0, wall_len - along)))
    if side < 2:
        x0 = room.x0 + offset
        y0 = room.y0 if side == 0 else room.y1 - across
        return Rect(x0, y0, x0 + along, y0 + across)
    y0 = room.y0 + offset
    x0 = room.x0 if side == 2 else room.x1 - across
    return Rect(x0, y0, x0 + across, y0 + along)


def _free_footprint(rng: np.random.Generator, room: Rect, sx: float, sy: float) -> Rect | None:
    """A rectangle standing free with a passage all round it inside the room."""
    span_x, span_y = room.w - 2 * _PASSAGE - sx, room.h - 2 * _PASSAGE - sy
    if span_x < 0 or span_y < 0:
        return None
    x0 = room.x0 + _PASSAGE + snap_down(float(rng.uniform(0.0, span_x)))
    y0 = room.y0 + _PASSAGE + snap_down(float(rng.uniform(0.0, span_y)))
    return Rect(x0, y0, x0 + sx, y0 + sy)


def _propose_piece(
    rng: np.random.Generator, recipe: _Recipe, room: Rect
) -> tuple[Box, Rect] | None:
    """One random pose for a recipe: the box and the axis-aligned rectangle it covers."""
    length = snap(float(rng.uniform(*recipe.length)), 0.1)
    depth = length if recipe.square else snap(float(rng.uniform(*recipe.depth)), 0.1)
    height = float(rng.uniform(*recipe.height))
    if recipe.place == "free":
        turn = recipe.may_turn and rng.random() < 0.5
        yaw = float(rng.uniform(0.0, math.pi / 2)) if turn else 0.0
        sx, sy = (length, depth) if rng.random() < 0.5 else (depth, length)
        # A turned box covers a wider axis-aligned rectangle; place that, keep the box centred.
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        ax, ay = c * sx + s * sy, s * sx + c * sy
        outer = _free_footprint(rng, room, snap(ax + 0.05, 0.1), snap(ay + 0.05, 0.1))
        if outer is None:
            return None
        inner = Rect(
            (outer.x0 + outer.x1 - sx) / 2,
            (outer.y0 + outer.y1 - sy) / 2,
            (outer.x0 + outer.x1 + sx) / 2,
            (outer.y0 + outer.y1 + sy) / 2,
        )
        return box_from_rect(inner, recipe.kind, height, yaw), outer
    along, across = (length, depth) if recipe.place == "wall" else (depth, length)
    rect = _wall_footprint(rng, room, along, across)
    if rect is None:
        return None
    return box_from_rect(rect, recipe.kind, height), rect


def _cell_slice(rect: Rect, shape: tuple[int, int], res: float) -> tuple[slice, slice]:
    """Rows/cols of the cells whose centres lie inside ``rect`` (clipped to the grid)."""
    c0, c1 = (max(0, min(shape[1], round(v / res))) for v in (rect.x0, rect.x1))
    r0, r1 = (max(0, min(shape[0], round(v / res))) for v in (rect.y0, rect.y1))
    return slice(r0, r1), slice(c0, c1)


def _room_stays_connected(occupied: np.ndarray, room: Rect, res: float) -> bool:
    """Is the robot's free space inside ``room`` still one 4-connected piece?

    Works on a crop around the room whose margin exceeds the robot radius, padded as free, so the
    free/blocked status of every cell in the room and its door gaps is the same as on the whole
    grid. Rooms meet only at doors, doors keep a furniture-free zone on both sides, so every room
    being one piece means the whole home is one piece.
    """
    margin = ROBOT_RADIUS + 3 * res
    rows, cols = _cell_slice(room.expand(margin), occupied.shape, res)
    crop = occupied[rows, cols]
    free = free_mask(crop, res, ROBOT_RADIUS, pad_free=True)
    labels, _ = ndimage.label(free)
    in_rows, in_cols = _cell_slice(room, occupied.shape, res)
    inside = labels[
        in_rows.start - rows.start : in_rows.stop - rows.start,
        in_cols.start - cols.start : in_cols.stop - cols.start,
    ]
    return len(np.unique(inside[inside > 0])) == 1


def furnish(
    rng: np.random.Generator,
    rooms: list[Rect],
    kinds: list[str],
    keepouts: list[Rect],
    occupied: np.ndarray,
    size: tuple[float, float],
) -> list[Box]:
    """Place each room's furniture, none inside a door's ``keepouts``; ``occupied`` (the walls'
    raster) is updated in place."""
    taken: list[Rect] = []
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

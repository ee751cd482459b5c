"""The floor-plan data model shared by world generation, pybullet, the fast backend and drawing.

A world is a set of extruded boxes (walls, furniture) in a world frame whose origin is the
lower-left corner of the plan, x right, y up, metres. Boxes are the only primitive on purpose:
the pybullet scene, the rasterised occupancy grid and the pictures are all built from the same
list, so what the lidar sees is exactly what collides.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Box:
    """An extruded rectangle standing on the floor."""

    cx: float
    cy: float
    hx: float  # half extent along the box's own x axis
    hy: float
    yaw: float = 0.0
    height: float = 1.0
    color: tuple[float, float, float] = (0.6, 0.6, 0.6)
    kind: str = "wall"

    def corners(self) -> np.ndarray:
        """(4, 2) corners counter-clockwise in the world frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float) * (self.hx, self.hy)
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + (self.cx, self.cy)


@dataclass(frozen=True)
class Room:
    """An axis-aligned room rectangle (inner faces of its walls)."""

    x0: float
    y0: float
    x1: float
    y1: float
    name: str = ""

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


@dataclass(frozen=True)
class World:
    name: str
    seed: int | None
    size_m: tuple[float, float]
    boxes: tuple[Box, ...]
    rooms: tuple[Room, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "size_m": list(self.size_m),
            "boxes": [asdict(b) for b in self.boxes],
            "rooms": [asdict(r) for r in self.rooms],
            "meta": self.meta,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> World:
        return cls(
            name=data["name"],
            seed=data["seed"],
            size_m=tuple(data["size_m"]),
            boxes=tuple(Box(**{**b, "color": tuple(b["color"])}) for b in data["boxes"]),
            rooms=tuple(Room(**r) for r in data["rooms"]),
            meta=data.get("meta", {}),
        )


@dataclass(frozen=True)
class OccupancyGrid:
    """``occupied[row, col]``; cell (r, c) has its centre at
    ``(origin_x + (c + 0.5) * res, origin_y + (r + 0.5) * res)`` (row 0 at the bottom, as in
    ``nav_msgs/OccupancyGrid``)."""

    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # type: ignore[return-value]

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (..., 2) integer (row, col); may lie outside the grid."""
        xy = np.asarray(xy, dtype=float)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=-1)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        rows, cols = self.shape
        xs = self.origin[0] + (np.arange(cols) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(rows) + 0.5) * self.resolution
        return xs, ys


def rasterize(world: World, resolution: float = 0.05) -> OccupancyGrid:
    """Mark every cell whose centre lies inside a box. Everything outside the plan is occupied."""
    width, height = world.size_m
    # The epsilon keeps float noise (3 * 0.05 / 0.05 = 3.0000000000000004) from adding a
    # wall-less strip of cells beyond the plan.
    cols = math.ceil(width / resolution - 1e-9)
    rows = math.ceil(height / resolution - 1e-9)
    occupied = np.zeros((rows, cols), dtype=bool)
    xs = (np.arange(cols) + 0.5) * resolution
    ys = (np.arange(rows) + 0.5) * resolution
    for box in world.boxes:
        reach = math.hypot(box.hx, box.hy)
        c0 = max(int((box.cx - reach) / resolution), 0)
        c1 = min(int((box.cx + reach) / resolution) + 1, cols)
        r0 = max(int((box.cy - reach) / resolution), 0)
        r1 = min(int((box.cy + reach) / resolution) + 1, rows)
        if c0 >= c1 or r0 >= r1:
            continue
        dx = xs[None, c0:c1] - box.cx
        dy = ys[r0:r1, None] - box.cy
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        # Rotate cell centres into the box frame and test the half extents.
        lx = c * dx + s * dy
        ly = -s * dx + c * dy
        occupied[r0:r1, c0:c1] |= (np.abs(lx) <= box.hx) & (np.abs(ly) <= box.hy)
    return OccupancyGrid(occupied=occupied, resolution=resolution)

"""Homes as a robot's SLAM map would show them: the worlds a real deployment loads.

A real home reaches pew-nav as a ROS ``map_server`` map (``sim_bridge.worlds.ros_map``), and such a
map differs from a generated plan in ways the policies never trained on. :func:`scanned_world`
turns a generated home into one, from its seed alone:

* **turned** by 5-40 degrees: a SLAM map's axes follow the robot's first pose, not the walls,
  so walls become staircases of 5 cm cells;
* **rasterised** at 5 cm, every box a full-height wall (a map has no heights or kinds) and
  everything outside the plan unknown;
* **ragged edges**: each cell on an obstacle's boundary is cleared, and each free cell next to
  one is filled, with probability ``edge_noise`` (scan-matching noise);
* **clutter**: small blobs of 1-3 cells (chair legs, bins, plant pots) in open floor.

The result goes through the same conversion as a ROS map file (``ros_map.world_from_masks``),
so a scanned world is exactly what ``load_ros_map`` makes of its YAML and PGM, which
:func:`save_scanned_map` writes for ``pew-nav sim --maps``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage

from sim_bridge.worlds.floorplan import World, rasterize
from sim_bridge.worlds.ros_map import save_ros_map, world_from_masks

RESOLUTION = 0.05  # m per cell, the common ROS map resolution and the training grid's
BORDER_M = 0.5  # unknown margin around the turned plan, as a SLAM map has


@dataclass(frozen=True)
class ScanStyle:
    """How far a scanned map departs from the plan (the defaults: a plausible real map)."""

    turn_deg: tuple[float, float] = (5.0, 40.0)
    edge_noise: float = 0.15
    clutter_per_m2: float = 0.15
    clutter_clearance_m: float = 0.5  # only where the floor is this open: no blocked doors

    def __post_init__(self) -> None:
        lo, hi = self.turn_deg
        if not 0.0 <= lo <= hi <= 90.0:
            raise ValueError(f"turn_deg must satisfy 0 <= low <= high <= 90, got {self.turn_deg}")
        if not 0.0 <= self.edge_noise <= 0.5:
            raise ValueError(f"edge_noise must be in [0, 0.5], got {self.edge_noise}")
        if self.clutter_per_m2 < 0.0 or self.clutter_clearance_m < 0.0:
            raise ValueError("clutter_per_m2 and clutter_clearance_m must be >= 0")


def _turned(world: World, angle: float) -> tuple[World, np.ndarray]:
    """The plan turned by ``angle`` about its centre and moved inside a border; also the
    turned outline's corners (4, 2), which bound the known part of the map."""
    w, h = world.size_m
    c, s = math.cos(angle), math.sin(angle)
    outline = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=float) - (w / 2, h / 2)
    outline = outline @ np.array([[c, s], [-s, c]])
    shift = -outline.min(axis=0) + BORDER_M
    size = outline.max(axis=0) - outline.min(axis=0) + 2 * BORDER_M
    boxes = []
    for b in world.boxes:
        x, y = b.cx - w / 2, b.cy - h / 2
        boxes.append(
            replace(b, cx=c * x - s * y + shift[0], cy=s * x + c * y + shift[1], yaw=b.yaw + angle)
        )
    turned = World(world.name, world.seed, (float(size[0]), float(size[1])), tuple(boxes))
    return turned, outline + shift


def _outside(outline: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Cells whose centre lies outside the convex ``outline`` (counter-clockwise corners)."""
    rows, cols = shape
    x = (np.arange(cols) + 0.5) * RESOLUTION
    y = (np.arange(rows) + 0.5) * RESOLUTION
    inside = np.ones(shape, dtype=bool)
    for k in range(4):
        (x0, y0), (x1, y1) = outline[k], outline[(k + 1) % 4]
        inside &= (x1 - x0) * (y[:, None] - y0) - (y1 - y0) * (x[None, :] - x0) >= 0
    return ~inside


def _ragged(occupied: np.ndarray, known: np.ndarray, p: float, rng) -> np.ndarray:
    """Clear boundary cells and fill cells next to them, each with probability ``p``."""
    grown = ndimage.binary_dilation(occupied)
    inner = occupied & ~ndimage.binary_erosion(occupied, border_value=1)
    outer = grown & ~occupied & known
    out = occupied.copy()
    out[inner & (rng.random(occupied.shape) < p)] = False
    out[outer & (rng.random(occupied.shape) < p)] = True
    return out


def _clutter(occupied: np.ndarray, known: np.ndarray, style: ScanStyle, rng) -> np.ndarray:
    """Small blobs on open floor, ``clutter_per_m2`` per square metre of it."""
    clearance = ndimage.distance_transform_edt(~occupied & known) * RESOLUTION
    rows, cols = np.nonzero(clearance >= style.clutter_clearance_m)
    out = occupied.copy()
    n = rng.poisson(style.clutter_per_m2 * rows.size * RESOLUTION**2)
    for i in rng.choice(rows.size, size=min(n, rows.size), replace=False):
        size = int(rng.integers(1, 4))
        out[rows[i] : rows[i] + size, cols[i] : cols[i] + size] = True
    return out


def scanned_masks(
    world: World, seed: int, style: ScanStyle | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, unknown) boolean masks, row 0 at the bottom, of ``world`` as a SLAM map.

    Deterministic in (``world``, ``seed``, ``style``)."""
    style = style or ScanStyle()
    rng = np.random.default_rng([seed, 7])
    angle = math.radians(rng.uniform(*style.turn_deg)) * rng.choice((-1.0, 1.0))
    turned, outline = _turned(world, angle)
    occupied = rasterize(turned, RESOLUTION).occupied
    unknown = _outside(outline, occupied.shape) & ~occupied
    known = ~unknown
    occupied = _ragged(occupied, known, style.edge_noise, rng)
    occupied = _clutter(occupied, known, style, rng)
    return occupied, unknown & ~occupied


def scanned_world(
    world: World, seed: int, name: str | None = None, style: ScanStyle | None = None
) -> World:
    """``world`` as a SLAM map of it, built as ``load_ros_map`` builds a map file."""
    occupied, unknown = scanned_masks(world, seed, style)
    out = world_from_masks(occupied, unknown, RESOLUTION, name or f"{world.name}-scan")
    # The plan's seed: the scanned map is made from it and belongs to its split.
    out = replace(out, seed=world.seed)
    out.meta.update({"source": "scanned", "plan": world.name, "scan_seed": seed})
    return out


def save_scanned_map(
    world: World, seed: int, yaml_path: str | Path, style: ScanStyle | None = None
) -> Path:
    """Write ``world``'s scanned map as a ROS map (YAML + PGM) that ``load_ros_map`` reads
    back into the same world; returns the YAML's path."""
    occupied, unknown = scanned_masks(world, seed, style)
    return save_ros_map(occupied, unknown, RESOLUTION, yaml_path)


__all__ = ["ScanStyle", "save_scanned_map", "scanned_masks", "scanned_world"]

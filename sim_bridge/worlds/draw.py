"""A world in words and pictures: :func:`describe`, :func:`plot_world`, :func:`draw_world`.

Pictures are drawn in the map's frame (the identity for a generated world), so a ROS map reads
as on the robot; matplotlib is imported only when a picture is asked for.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.geometry import COLORS, STRUCTURE_KINDS
from sim_bridge.worlds.reachability import area_m2
from sim_bridge.worlds.ros_map import has_map_frame, map_from_world, map_origin
from sim_bridge.worlds.splits import name_split, seed_split


def world_split(world: World) -> str:
    """'train', 'val' or 'test' (``sim_bridge.worlds.splits``), 'other' for maps and stray seeds."""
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
        **_map_frame(world),
    }


def _map_frame(world: World) -> dict[str, Any]:
    """A ROS map's or SDF world's frame for ``describe``: where pew-nav's world (0, 0) lies in
    it (the YAML's origin; the plan's corner in the SDF world) and the known area's bounding
    box (an SDF world's whole plan) in map coordinates."""
    if not has_map_frame(world):
        return {}
    frame: dict[str, Any] = {
        "origin": [float(v) for v in map_origin(world)],
        "known_box": [round(v, 6) for v in view_box(world)],
    }
    if world.meta.get("source") == "ros_map":
        frame["mode"] = world.meta.get("mode", "trinary")
    return {"map_frame": frame}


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
    from matplotlib.transforms import Affine2D
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    width, height = world.size_m
    # Everything is given in the world frame and drawn in the map's (identity for a generated
    # world): a ROS map's axes read as on the robot, its origin yaw included.
    ox, oy, oyaw = map_origin(world)
    tr = Affine2D().rotate(oyaw).translate(ox, oy) + ax.transData
    ax.add_patch(
        Rectangle((0, 0), width, height, facecolor=(0.98, 0.97, 0.94), zorder=0, transform=tr)
    )
    patches = [Polygon(b.corners(), closed=True) for b in world.boxes]
    faces = [b.color for b in world.boxes]
    edges = [tuple(0.6 * c for c in b.color) for b in world.boxes]
    ax.add_collection(
        PatchCollection(
            patches, facecolors=faces, edgecolors=edges, linewidths=0.5, zorder=2, transform=tr
        )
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
                transform=tr,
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
            transform=tr,
        )
    for item in trajectories or ():
        xy, label, colour = _trajectory_parts(item)
        ax.plot(
            xy[:, 0],
            xy[:, 1],
            "-",
            linewidth=1.5,
            color=colour,
            label=label or None,
            zorder=4,
            transform=tr,
        )
    for item in points or ():
        x, y, label, colour = _point_parts(item)
        ax.plot(
            [x], [y], "o", markersize=6, color=colour, label=label or None, zorder=5, transform=tr
        )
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
    x0, y0, x1, y1 = view_box(world)
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(math.ceil(x0), x1 + 1e-9, 1.0), minor=True)
    ax.set_yticks(np.arange(math.ceil(y0), y1 + 1e-9, 1.0), minor=True)
    ax.grid(which="minor", color=(0.9, 0.9, 0.9), linewidth=0.4)
    frame = ", map frame" if has_map_frame(world) else ""
    ax.set_xlabel(f"x [m{frame}]")
    ax.set_ylabel(f"y [m{frame}]")
    return ax


def view_box(world: World) -> tuple[float, float, float, float]:
    """What a picture shows, in the map frame: the whole plan of a generated world or an SDF
    world, the known cells' bounding box of a ROS map (its unknown border left out)."""
    box = world.meta.get("known_box")
    if not has_map_frame(world) or box is None:
        return (0.0, 0.0, float(world.size_m[0]), float(world.size_m[1]))
    bx0, by0, bx1, by1 = box
    corners = map_from_world(world, [[bx0, by0], [bx1, by0], [bx1, by1], [bx0, by1]])
    (x0, y0), (x1, y1) = corners.min(axis=0), corners.max(axis=0)
    return (float(x0), float(y0), float(x1), float(y1))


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

    x0, y0, x1, y1 = view_box(world)
    width, height = x1 - x0, y1 - y0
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

"""The lattice, the palette and the rectangle helpers every world builder shares.

Generated homes (:mod:`sim_bridge.worlds.generate`), their furniture
(:mod:`sim_bridge.worlds.furniture`) and ROS maps (:mod:`sim_bridge.worlds.ros_map`) all end as
:class:`~sim_bridge.worlds.floorplan.Box` objects made here, so pybullet, the raster and the
pictures agree on what is solid and what colour it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_bridge.worlds.floorplan import Box

LATTICE = 0.05  # every wall face, door jamb and furniture edge lies on this lattice
EPS = 1e-6

WALL_THICKNESS = 0.10
OUTER_WALL_THICKNESS = 0.15
WALL_HEIGHT = 2.5


COLORS: dict[str, tuple[float, float, float]] = {
    "wall": (0.82, 0.82, 0.82),  # light grey
    "unknown": (0.45, 0.45, 0.45),  # ROS map cells of unknown occupancy
    "table": (0.76, 0.56, 0.33),  # light oak
    "couch": (0.27, 0.40, 0.70),  # blue
    "shelf": (0.42, 0.27, 0.16),  # dark walnut
    "bed": (0.86, 0.52, 0.62),  # pink
    "box": (0.90, 0.76, 0.42),  # cardboard
    "pillar": (0.45, 0.50, 0.58),  # slate
    "cylinder": (0.35, 0.62, 0.55),  # SDF world cylinders: teal
    "sphere": (0.62, 0.45, 0.70),  # SDF world spheres: violet
}
STRUCTURE_KINDS = frozenset({"wall", "unknown"})  # not counted as obstacles by describe()


# --------------------------------------------------------------------------------------------
# Geometry helpers


def snap(value: float, step: float = LATTICE) -> float:
    """Nearest lattice point, rounded so the JSON carries no float noise."""
    return round(round(value / step) * step, 6)


def snap_down(value: float, step: float = LATTICE) -> float:
    """Lattice point at or below ``value`` (a random offset never overshoots its range)."""
    return round(math.floor(value / step + 1e-9) * step, 6)


@dataclass(frozen=True)
class Rect:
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

    def expand(self, d: float) -> Rect:
        return Rect(self.x0 - d, self.y0 - d, self.x1 + d, self.y1 + d)

    def overlaps(self, other: Rect) -> bool:
        """Positive-area intersection (touching edges do not count)."""
        return (
            self.x0 < other.x1 - EPS
            and other.x0 < self.x1 - EPS
            and self.y0 < other.y1 - EPS
            and other.y0 < self.y1 - EPS
        )

    def within(self, other: Rect) -> bool:
        return (
            self.x0 >= other.x0 - EPS
            and self.y0 >= other.y0 - EPS
            and self.x1 <= other.x1 + EPS
            and self.y1 <= other.y1 + EPS
        )


def box_from_rect(rect: Rect, kind: str, height: float, yaw: float = 0.0) -> Box:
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

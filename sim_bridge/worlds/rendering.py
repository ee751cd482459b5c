"""How every camera renders a world, so pybullet's and the ray-cast camera's pictures agree.

The floor colour, the light and the near and far planes: pybullet's TinyRenderer is given these
explicitly on every render (:mod:`sim_bridge.bridge.pybullet_sim`), and
:mod:`sim_bridge.grid.raycast_camera` shades with the same values.
"""

from __future__ import annotations

import math

from sim_bridge.worlds.floorplan import World

FLOOR_COLOR = (0.82, 0.8, 0.76)
# A directional light in the world frame and TinyRenderer's ambient, diffuse and specular
# coefficients (pybullet's defaults).
LIGHT_DIRECTION = (0.4, 0.3, 1.0)
LIGHT_COEFFS = (0.6, 0.35, 0.05)
CAMERA_NEAR_M = 0.05


def camera_far(world: World) -> float:
    """The camera's far plane: beyond the plan's diagonal, so nothing in the world is cut."""
    return max(10.0, math.hypot(*world.size_m))

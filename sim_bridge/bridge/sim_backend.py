"""The interface the bridge drives a simulated robot through, and the one place that picks one.

Two classes implement it: :class:`sim_bridge.bridge.pybullet_sim.PybulletSim` (dynamics, ray-cast
lidar, contact points) and :class:`sim_bridge.bridge.kinematic_sim.KinematicSim` (the training
env's arc kinematics, grid lidar and disc-vs-cells collision, the ray-cast camera).
:class:`SimBackend` is written from what :class:`sim_bridge.bridge.node.Bridge` calls, so either
can stand behind it, and ``tests/test_sim_backend.py`` checks that both do.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from pew_runtime.contract.spec import Spec
from sim_bridge.bridge.pybullet_sim import PybulletSim, SimOdometry
from sim_bridge.worlds.floorplan import World

# ``pew-nav sim --physics`` choices, in the order ``--help`` lists them.
PHYSICS = ("pybullet", "kinematic")


@runtime_checkable
class SimBackend(Protocol):
    """One simulated diff-drive robot in one world, advanced only by :meth:`step`.

    Poses are ``(x, y, yaw)`` of the base frame in the world frame; ``scan()`` and ``camera()``
    follow :mod:`pew_runtime.contract.spec`; ``time`` is simulated seconds and never goes back, not
    even on :meth:`reset`, so a ``/clock`` published from it stays monotonic.
    """

    time_step: float  # s; step(dt) advances round(dt / time_step) of these (at least one)

    @property
    def time(self) -> float:
        """Simulated seconds since construction."""
        ...

    @property
    def wheel_command(self) -> tuple[float, float]:
        """The (clipped) wheel speeds last commanded, rad/s."""
        ...

    def reset(self, pose: tuple[float, float, float]) -> None:
        """Place the robot at rest at ``pose`` with the wheels stopped."""
        ...

    def set_wheel_speeds(self, left: float, right: float) -> None:
        """Command wheel speeds in rad/s (positive rolls forward), clipped to the spec limit."""
        ...

    def step(self, dt: float) -> None:
        """Advance ``dt`` seconds, a whole number of ``time_step`` s (at least one)."""
        ...

    def pose(self) -> tuple[float, float, float]:
        """Ground-truth ``(x, y, yaw)``."""
        ...

    def odometry(self) -> SimOdometry:
        """Pose in the world frame and twist in the robot frame, stamped with ``time``."""
        ...

    def in_collision(self) -> bool:
        """Whether the robot touches the world (the floor does not count)."""
        ...

    def scan(self) -> np.ndarray:
        """(beams,) float32 lidar ranges in metres; ``inf`` for no return within range_max."""
        ...

    def camera(self) -> np.ndarray:
        """(height, width, 3) uint8 rgb8 image from the forward camera."""
        ...

    def close(self) -> None:
        """Release the physics (safe to call twice)."""
        ...


def open_sim(
    physics: str,
    world: World,
    spec: Spec,
    *,
    gui: bool = False,
    seed: int = 0,
    odom_noise: float = 0.0,
) -> SimBackend:
    """A new sim of kind ``physics`` (one of :data:`PHYSICS`) for ``world``."""
    if physics == "kinematic":
        from sim_bridge.bridge.kinematic_sim import KinematicSim  # numba: only when asked for

        return KinematicSim(world, spec, gui=gui, seed=seed, odom_noise=odom_noise)
    if physics == "pybullet":
        return PybulletSim(world, spec, gui=gui, seed=seed, odom_noise=odom_noise)
    raise ValueError(f"physics must be one of {', '.join(PHYSICS)}, got {physics!r}")

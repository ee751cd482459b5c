"""The training env's robot behind the bridge's sim interface (``pew-nav sim --physics kinematic``).

:class:`KinematicSim` is a drop-in for :class:`sim_bridge.bridge.pybullet_sim.PybulletSim` as the
bridge uses it (both are :class:`sim_bridge.bridge.sim_backend.SimBackend`), but the robot moves,
senses and collides exactly as in the in-process evaluation (``training.envs.hl.HLVecEnv`` on
:class:`~sim_bridge.grid.fast_backend.GridWorldBackend`):

* motion: the exact arc of constant wheel speeds over one control period
  (``GridWorldBackend.step_diff_drive``), no dynamics, so a command takes effect at once;
* lidar: the grid lidar by cell faces (``GridWorldBackend.cast``) at the new pose;
* collision: the robot disc against the occupied cells (``GridWorldBackend.collides``),
  checked once per control period, as the env checks it;
* camera: :class:`~sim_bridge.grid.raycast_camera.RaycastCamera` at the kinematic pose, the
  training env's camera, which gives pybullet's TinyRenderer images pixel for pixel (with
  ``gui=True`` a pybullet scene is built and rendered instead, so there is a window to watch);
* odometry: the pose, and the twist of the wheel speeds applied during the last period (what
  the env's LL observation calls the wheel speeds).

So the bridge + runtime path differs from the in-process one only by ONNX vs torch, the
float32/float64 wire encoding and the runtime's decision timing, which is what
``pew-nav eval --through-runtime`` measures. One physics "step" is one control period.
"""

from __future__ import annotations

import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.bridge.pybullet_sim import OdometryNoise, PybulletSim, SimOdometry
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.grid.raycast_camera import RaycastCamera
from sim_bridge.worlds.floorplan import World

# The resolution training.worlds.nav_worlds.NavWorld rasterises at (GridWorldBackend.from_world's).
GRID_RESOLUTION_M = 0.05


class KinematicSim:
    """Grid kinematics, lidar and collision, the training env's camera; the ``PybulletSim``
    interface."""

    def __init__(
        self,
        world: World,
        spec: Spec = DEFAULT_SPEC,
        *,
        gui: bool = False,
        seed: int = 0,
        odom_noise: float = 0.0,
    ) -> None:
        self.world, self.spec, self.gui = world, spec, gui
        self.odom_noise = OdometryNoise(seed, odom_noise)
        self.time_step = spec.control.ll_period_s
        # One numba thread, as NavWorld: the bridge shares the cores with the runtime.
        self.backend = GridWorldBackend.from_world(world, spec, GRID_RESOLUTION_M, threads=1)
        self._render = PybulletSim(world, spec, gui=gui, seed=seed) if gui else None
        self._camera = RaycastCamera(world, spec)
        self._steps = 0
        self._pose = np.zeros(3)
        self._targets = np.zeros(2)  # commanded for the next period
        self._applied = np.zeros(2)  # applied during the last period (the odometry's twist)
        self._placed = False  # the pybullet robot stands at self._pose (for the camera)
        self.reset((world.size_m[0] / 2.0, world.size_m[1] / 2.0, 0.0))

    # ----------------------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self._render is not None:
            self._render.close()

    def __enter__(self) -> KinematicSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def time(self) -> float:
        # A count of periods, not a float sum, so episode limits land on whole periods.
        return self._steps * self.time_step

    @property
    def wheel_command(self) -> tuple[float, float]:
        return float(self._targets[0]), float(self._targets[1])

    # ----------------------------------------------------------------------------- control
    def reset(self, pose: tuple[float, float, float]) -> None:
        self.odom_noise.restart()
        self._pose = np.array([float(v) for v in pose], dtype=np.float64)
        self._targets[:] = 0.0
        self._applied[:] = 0.0
        self._placed = False

    def set_wheel_speeds(self, left: float, right: float) -> None:
        limit = self.spec.robot.max_wheel_speed
        self._targets = np.clip(np.array([left, right], dtype=np.float64), -limit, limit)

    def step(self, dt: float) -> None:
        """Advance ``round(dt / period)`` control periods (at least one)."""
        n = max(1, round(dt / self.time_step))
        for _ in range(n):
            wheels = self._targets[None].copy()
            self._pose = self.backend.step_diff_drive(self._pose[None], wheels, self.time_step)[0]
            self._applied = self._targets.copy()
            self._steps += 1
        self._placed = False

    # ----------------------------------------------------------------------------- state
    def pose(self) -> tuple[float, float, float]:
        return float(self._pose[0]), float(self._pose[1]), float(self._pose[2])

    def odometry(self) -> SimOdometry:
        robot = self.spec.robot
        wl, wr = (float(v) for v in self._applied)
        v = robot.wheel_radius * (wl + wr) / 2.0
        w = robot.wheel_radius * (wr - wl) / robot.wheel_separation
        values = np.array([*self._pose, v, 0.0, w, wl, wr])
        values = self.odom_noise.apply(values)
        return SimOdometry(*(float(x) for x in values), stamp=self.time)

    def in_collision(self) -> bool:
        return bool(self.backend.collides(self._pose[None, :2])[0])

    # ----------------------------------------------------------------------------- sensors
    def scan(self) -> np.ndarray:
        return self.backend.cast(self._pose)

    def camera(self) -> np.ndarray:
        if self._render is None:
            return self._camera.image(self.pose())
        if not self._placed:
            self._render.reset(self.pose())
            self._placed = True
        return self._render.camera()

"""A pybullet stand-in for the robot: physics, a 2D lidar, a forward RGB camera, odometry.

One :class:`PybulletSim` owns one ``BulletClient`` (so several sims can live in one process, e.g.
evaluation workers or a determinism test). The world's boxes become static bodies, the robot is
``assets/diff_drive.urdf`` driven by velocity-controlled wheel motors, and the sensors follow the
:mod:`pew_runtime.contract.spec` conventions:

* poses are ``(x, y, yaw)`` of the robot's base frame (the axle centre on the floor plan) in the
  world frame (origin lower-left, x right, y up);
* ``scan()`` ranges are from the lidar origin (robot centre at the lidar mount height), beam ``i``
  at ``angle_min + i * angle_increment`` in the robot frame (x forward, y left), ``inf`` where
  nothing is hit within ``range_max`` and clipped up to ``range_min`` for closer hits (the same
  convention as :mod:`sim_bridge.grid.fast_backend`);
* ``time`` is simulated seconds since construction; it never goes back, not even on ``reset``,
  so a ``/clock`` published from it stays monotonic.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from importlib import resources
from types import TracebackType

import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.bridge.static_mesh import box_meshes
from sim_bridge.worlds.floorplan import Box, World
from sim_bridge.worlds.rendering import (
    CAMERA_NEAR_M,
    FLOOR_COLOR,
    LIGHT_COEFFS,
    LIGHT_DIRECTION,
    camera_far,
)

URDF_NAME = "diff_drive.urdf"
# pybullet silently drops links beyond 127 per multibody (checked with 3.2.7), so the world is
# built from chunks of one base box plus up to this many link boxes.
_MAX_LINKS_PER_BODY = 127
# How the world's boxes become static bodies. "boxes": multibodies of box links, exact box-box
# contacts, quick to build for a generated home (~30 boxes). "mesh": one culled triangle mesh per
# colour (sim_bridge.bridge.static_mesh); on a scanned map of ~1,200 cell boxes a physics step, a
# scan and a camera image are many times faster than as boxes, with the same images pixel for
# pixel (benchmarks/bench_sim_geometry.py; docs/results.md, "pybullet's world geometry: boxes or
# meshes"). "auto" takes meshes past one multibody's worth.
GEOMETRIES = ("auto", "boxes", "mesh")
_MESH_ABOVE_BOXES = _MAX_LINKS_PER_BODY + 1
# getClosestPoints distance below which the robot counts as touching the world. A few mm so a
# robot resting against a wall (the solver keeps it ~0 to 1 mm off) reliably reports contact.
COLLISION_TOLERANCE_M = 0.005
# Stall torque of each wheel motor. Far above what friction can transmit (~1 N m at mu = 1 for a
# 5 kg base), so the wheels track their target speed and traction, not the motor, is the limit.
_WHEEL_MAX_TORQUE_NM = 5.0
_WHEEL_FRICTION = 1.0
_FLOOR_FRICTION = 1.0


@dataclass(frozen=True)
class SimOdometry:
    """The simulated robot's true state, published as the ``Odometry`` message: base pose in the
    world frame, twist in the robot frame (as ``nav_msgs/Odometry``)."""

    x: float
    y: float
    yaw: float
    vx: float  # m/s, forward
    vy: float  # m/s, left (≈ 0 for a non-slipping diff drive)
    wz: float  # rad/s, counter-clockwise
    wheel_left: float  # rad/s, measured joint velocity
    wheel_right: float
    stamp: float  # sim seconds


class OdometryNoise:
    """Gaussian noise of std ``std`` on every odometry field (yaw wrapped), one stream per
    placement of the robot: ``restart`` (each reset) seeds it from ``(seed, placements so far)``,
    so an episode's noise never depends on how many odometry messages came before it."""

    def __init__(self, seed: int, std: float) -> None:
        if std < 0:
            raise ValueError(f"odom_noise must be >= 0, got {std}")
        self.seed, self.std = seed, std
        self._placements = 0
        self._rng = np.random.default_rng((seed, 0))

    def restart(self) -> None:
        self._rng = np.random.default_rng((self.seed, self._placements))
        self._placements += 1

    def apply(self, values: np.ndarray) -> np.ndarray:
        """``values`` = (x, y, yaw, ...) with noise added (unchanged when ``std`` is 0)."""
        if self.std == 0:
            return values
        noisy = values + self._rng.normal(0.0, self.std, size=values.shape)
        noisy[2] = math.remainder(noisy[2], 2.0 * math.pi)
        return noisy


def urdf_path() -> str:
    """Filesystem path of the packaged robot URDF."""
    return str(resources.files("sim_bridge").joinpath("assets", URDF_NAME))


def _chunks(items: Sequence[Box], size: int) -> Iterator[Sequence[Box]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null for the block: C code prints past sys.stdout, and a
    stray line on stdout breaks tools that parse ours (``pew-nav eval``, the benchmarks' JSON)."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 at all: nothing to protect
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class PybulletSim:
    """Physics simulation of one diff-drive robot in a box world.

    Args:
        world: the floor plan; every box becomes a static collider with its colour.
        spec: robot and sensor contract. The URDF's geometry must match ``spec.robot``.
        gui: open the pybullet GUI (and render the camera with OpenGL) instead of DIRECT mode.
        seed: seeds the odometry-noise generator; the physics itself is deterministic.
        odom_noise: standard deviation of the gaussian noise added to every odometry field
            (m, rad, m/s, rad/s alike); 0 gives ground truth.
        time_step: physics step in seconds; ``step(dt)`` runs ``round(dt / time_step)`` of them.
            1/120 s drives as straight and turns as accurately as 1/240 s here (measured) at
            half the cost, which keeps the bridge's lockstep loop fast (its real-time factor:
            ``benchmarks/bench_sim.py``, target >= 20x).
        geometry: ``"boxes"``, ``"mesh"`` or ``"auto"`` (see :data:`GEOMETRIES`): how the
            world's boxes are built. Both give the same scans, images and contacts.
    """

    def __init__(
        self,
        world: World,
        spec: Spec = DEFAULT_SPEC,
        *,
        gui: bool = False,
        seed: int = 0,
        odom_noise: float = 0.0,
        time_step: float = 1.0 / 120.0,
        geometry: str = "auto",
    ) -> None:
        if geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be one of {', '.join(GEOMETRIES)}, got {geometry!r}")
        if time_step <= 0:
            raise ValueError(f"time_step must be > 0, got {time_step}")
        self.world = world
        self.spec = spec
        self.gui = gui
        self.time_step = time_step
        if geometry == "auto":
            geometry = "mesh" if len(world.boxes) > _MESH_ABOVE_BOXES else "boxes"
        self.geometry = geometry
        self.odom_noise = OdometryNoise(seed, odom_noise)
        self._time = 0.0
        with _quiet_stdout():  # pybullet's C side prints "argv[0]=" on connect
            self._client: BulletClient | None = BulletClient(
                connection_mode=pb.GUI if gui else pb.DIRECT
            )
        self._wheel_targets = (0.0, 0.0)
        try:
            self._build()
        except BaseException:
            self.close()  # a half-built sim must not leak its physics server
            raise
        self.reset((world.size_m[0] / 2.0, world.size_m[1] / 2.0, 0.0))

    def _build(self) -> None:
        bc = self.client
        if self.gui:
            bc.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0)
        bc.setGravity(0.0, 0.0, -9.81)
        bc.setTimeStep(self.time_step)
        self._floor = self._build_floor()
        build = self._build_meshes if self.geometry == "mesh" else self._build_boxes
        self.world_bodies: tuple[int, ...] = tuple(build(self.world.boxes))
        self.robot = self._load_robot()
        self._left, self._right = self._find_wheel_joints()
        self._com_offset = np.asarray(bc.getDynamicsInfo(self.robot, -1)[3], dtype=float)
        self._check_geometry()
        self._beam_dirs = self._beam_directions()

    # ----------------------------------------------------------------------------- lifecycle
    def __enter__(self) -> PybulletSim:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Disconnect the physics client; safe to call twice."""
        if self._client is not None:
            self._client.disconnect()
            self._client = None

    @property
    def client(self) -> BulletClient:
        if self._client is None:
            raise RuntimeError("PybulletSim is closed")
        return self._client

    @property
    def time(self) -> float:
        """Simulated seconds since construction."""
        return self._time

    @property
    def wheel_command(self) -> tuple[float, float]:
        """The (clipped) wheel speeds last commanded, rad/s."""
        return self._wheel_targets

    # ----------------------------------------------------------------------------- building
    def _build_floor(self) -> int:
        bc = self.client
        shape = bc.createCollisionShape(pb.GEOM_PLANE)
        w, h = self.world.size_m
        # A thin visual slab the size of the plan, so the camera sees a floor and not the void.
        visual = bc.createVisualShape(
            pb.GEOM_BOX,
            halfExtents=[w / 2, h / 2, 0.001],
            visualFramePosition=[w / 2, h / 2, -0.001],
            rgbaColor=[*FLOOR_COLOR, 1.0],
        )
        floor = bc.createMultiBody(0, shape, visual, [0, 0, 0])
        bc.changeDynamics(floor, -1, lateralFriction=_FLOOR_FRICTION)
        return floor

    def _box_shapes(self, box: Box) -> tuple[int, int, list[float], tuple[float, ...]]:
        bc = self.client
        half = [box.hx, box.hy, box.height / 2.0]
        col = bc.createCollisionShape(pb.GEOM_BOX, halfExtents=half)
        vis = bc.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[*box.color, 1.0])
        return col, vis, [box.cx, box.cy, box.height / 2.0], _yaw_quat(box.yaw)

    def _build_boxes(self, boxes: Sequence[Box]) -> list[int]:
        """Static boxes, many per multibody: one body per box makes a 200-box world slow."""
        bc = self.client
        bodies = []
        for chunk in _chunks(boxes, _MAX_LINKS_PER_BODY + 1):
            shapes = [self._box_shapes(b) for b in chunk]
            base_col, base_vis, base_pos, base_orn = shapes[0]
            links = shapes[1:]
            # The first box is the base; link frames are given relative to it.
            inv_pos, inv_orn = bc.invertTransform(base_pos, base_orn)
            frames = [bc.multiplyTransforms(inv_pos, inv_orn, s[2], s[3]) for s in links]
            n = len(links)
            body = bc.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=base_col,
                baseVisualShapeIndex=base_vis,
                basePosition=base_pos,
                baseOrientation=base_orn,
                linkMasses=[0.0] * n,
                linkCollisionShapeIndices=[s[0] for s in links],
                linkVisualShapeIndices=[s[1] for s in links],
                linkPositions=[f[0] for f in frames],
                linkOrientations=[f[1] for f in frames],
                linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n,
                linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
                linkParentIndices=[0] * n,
                linkJointTypes=[pb.JOINT_FIXED] * n,
                linkJointAxis=[[0.0, 0.0, 1.0]] * n,
            )
            bodies.append(body)
        return bodies

    def _build_meshes(self, boxes: Sequence[Box]) -> list[int]:
        """Static concave meshes of the boxes' visible faces, one body per mesh."""
        bc = self.client
        bodies = []
        for mesh in box_meshes(boxes):
            vertices, indices = mesh.vertices.tolist(), mesh.indices.tolist()
            col = bc.createCollisionShape(pb.GEOM_MESH, vertices=vertices, indices=indices)
            vis = bc.createVisualShape(
                pb.GEOM_MESH,
                vertices=vertices,
                indices=indices,
                normals=mesh.normals.tolist(),  # without them the faces shade unlike boxes'
                rgbaColor=[*mesh.color, 1.0],
            )
            body = bc.createMultiBody(0, col, vis, [0.0, 0.0, 0.0])
            # A triangle mesh keeps a default margin that puts the robot ~1 mm closer than it
            # is; at 0 getClosestPoints reads the true clearance (measured to 0.1 mm).
            bc.changeDynamics(body, -1, collisionMargin=0.0)
            bodies.append(body)
        return bodies

    def _load_robot(self) -> int:
        bc = self.client
        flags = pb.URDF_USE_INERTIA_FROM_FILE | pb.URDF_USE_IMPLICIT_CYLINDER
        robot = bc.loadURDF(urdf_path(), [0, 0, 0.1], flags=flags)
        # No damping: the base should coast like the kinematic model, not feel syrup.
        bc.changeDynamics(robot, -1, linearDamping=0.0, angularDamping=0.0)
        return robot

    def _find_wheel_joints(self) -> tuple[int, int]:
        bc = self.client
        names = {
            bc.getJointInfo(self.robot, j)[1].decode(): j
            for j in range(bc.getNumJoints(self.robot))
        }
        for name, j in names.items():
            friction = _WHEEL_FRICTION if "wheel" in name else 0.0
            # Frictionless casters: the base rides on the driven wheels, which is what makes
            # equal speeds go straight and opposite speeds turn about the axle centre.
            bc.changeDynamics(
                self.robot, j, lateralFriction=friction, rollingFriction=0.0, spinningFriction=0.0
            )
        return names["left_wheel_joint"], names["right_wheel_joint"]

    def _check_geometry(self) -> None:
        """Fail loudly if the URDF and the spec describe different robots."""
        bc = self.client
        robot = self.spec.robot
        body_radius = bc.getCollisionShapeData(self.robot, -1)[0][3][1]
        wheel_radius = bc.getCollisionShapeData(self.robot, self._left)[0][3][1]
        yl = bc.getJointInfo(self.robot, self._left)[14][1]
        yr = bc.getJointInfo(self.robot, self._right)[14][1]
        found = {
            "body_radius": body_radius,
            "wheel_radius": wheel_radius,
            "wheel_separation": yl - yr,
        }
        for name, value in found.items():
            if not math.isclose(value, getattr(robot, name), abs_tol=1e-6):
                raise ValueError(
                    f"{URDF_NAME} has {name} {value:.4f} but spec.robot.{name} is "
                    f"{getattr(robot, name):.4f}"
                )
        # scan() does not filter the robot out of its own rays, which is sound only while the
        # lidar plane clears the body.
        shape = bc.getCollisionShapeData(self.robot, -1)[0]
        body_top = robot.wheel_radius + self._com_offset[2] + shape[5][2] + shape[3][0] / 2.0
        if self.spec.lidar.mount_height <= body_top:
            raise ValueError(
                f"spec.lidar.mount_height {self.spec.lidar.mount_height} m is not above the "
                f"{URDF_NAME} body top ({body_top:.3f} m): the lidar would see the robot"
            )

    def _beam_directions(self) -> np.ndarray:
        lidar = self.spec.lidar
        angles = lidar.angle_min + np.arange(lidar.beams) * lidar.angle_increment
        return np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)

    # ----------------------------------------------------------------------------- control
    def reset(self, pose: tuple[float, float, float]) -> None:
        """Place the robot at rest at ``(x, y, yaw)`` with the wheels stopped."""
        self.odom_noise.restart()
        bc = self.client
        x, y, yaw = (float(v) for v in pose)
        base_z = self.spec.robot.wheel_radius  # the base frame is the axle, one radius up
        quat = _yaw_quat(yaw)
        com, _ = bc.multiplyTransforms(
            [x, y, base_z], quat, self._com_offset.tolist(), [0, 0, 0, 1]
        )
        bc.resetBasePositionAndOrientation(self.robot, com, quat)
        bc.resetBaseVelocity(self.robot, [0, 0, 0], [0, 0, 0])
        for joint in (self._left, self._right):
            bc.resetJointState(self.robot, joint, 0.0, 0.0)
        self.set_wheel_speeds(0.0, 0.0)

    def set_wheel_speeds(self, left: float, right: float) -> None:
        """Command wheel speeds in rad/s (positive rolls forward), clipped to the spec limit."""
        limit = self.spec.robot.max_wheel_speed
        targets = [float(np.clip(left, -limit, limit)), float(np.clip(right, -limit, limit))]
        self._wheel_targets = (targets[0], targets[1])
        self.client.setJointMotorControlArray(
            self.robot,
            [self._left, self._right],
            pb.VELOCITY_CONTROL,
            targetVelocities=targets,
            forces=[_WHEEL_MAX_TORQUE_NM] * 2,
        )

    def step(self, dt: float) -> None:
        """Advance the physics by ``dt`` seconds (a whole number of physics steps, at least 1)."""
        n = max(1, round(dt / self.time_step))
        bc = self.client
        for _ in range(n):
            bc.stepSimulation()
        self._time += n * self.time_step

    # ----------------------------------------------------------------------------- state
    def _base_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """World position of the base (axle) frame and its 3x3 rotation."""
        bc = self.client
        com, quat = bc.getBasePositionAndOrientation(self.robot)
        rot = np.asarray(bc.getMatrixFromQuaternion(quat), dtype=float).reshape(3, 3)
        return np.asarray(com, dtype=float) - rot @ self._com_offset, rot

    def pose(self) -> tuple[float, float, float]:
        """Ground-truth ``(x, y, yaw)`` of the base frame."""
        origin, rot = self._base_frame()
        return float(origin[0]), float(origin[1]), math.atan2(rot[1, 0], rot[0, 0])

    def odometry(self) -> SimOdometry:
        """Ground-truth odometry, plus gaussian noise of std ``odom_noise`` on every field."""
        bc = self.client
        x, y, yaw = self.pose()
        lin, ang = bc.getBaseVelocity(self.robot)
        c, s = math.cos(yaw), math.sin(yaw)
        values = np.array(
            [
                x,
                y,
                yaw,
                c * lin[0] + s * lin[1],
                -s * lin[0] + c * lin[1],
                ang[2],
                bc.getJointState(self.robot, self._left)[1],
                bc.getJointState(self.robot, self._right)[1],
            ]
        )
        values = self.odom_noise.apply(values)
        return SimOdometry(*(float(v) for v in values), stamp=self._time)

    def in_collision(self) -> bool:
        """Whether any part of the robot touches a world box (the floor does not count)."""
        bc = self.client
        return any(
            bc.getClosestPoints(self.robot, body, COLLISION_TOLERANCE_M)
            for body in self.world_bodies
        )

    # ----------------------------------------------------------------------------- sensors
    def scan(self) -> np.ndarray:
        """(beams,) float32 lidar ranges in metres; ``inf`` for no return within range_max."""
        lidar = self.spec.lidar
        origin, rot = self._base_frame()
        origin = origin + rot @ np.array(
            [0.0, 0.0, lidar.mount_height - self.spec.robot.wheel_radius]
        )
        dirs = self._beam_dirs @ rot.T
        ray_to = origin + dirs * lidar.range_max
        starts = np.broadcast_to(origin, ray_to.shape)
        hits = self.client.rayTestBatch(starts.tolist(), ray_to.tolist())
        # The robot's geometry stays below the lidar plane, so no hit is filtered out: a hit on
        # the robot itself would mean it has tipped over, and should show.
        hit_ids = np.fromiter((h[0] for h in hits), dtype=np.int64, count=lidar.beams)
        fractions = np.fromiter((h[2] for h in hits), dtype=np.float64, count=lidar.beams)
        ranges = np.where(hit_ids >= 0, fractions * lidar.range_max, np.inf)
        return np.maximum(ranges, lidar.range_min).astype(np.float32)

    def camera(self) -> np.ndarray:
        """(height, width, 3) uint8 rgb8 image from the forward camera."""
        cam = self.spec.camera
        origin, rot = self._base_frame()
        eye = origin + rot @ np.array([0.0, 0.0, cam.mount_height - self.spec.robot.wheel_radius])
        forward, up = rot[:, 0], rot[:, 2]
        bc = self.client
        view = bc.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist())
        aspect = cam.width / cam.height
        vfov = 2.0 * math.degrees(math.atan(math.tan(math.radians(cam.hfov_deg) / 2.0) / aspect))
        proj = bc.computeProjectionMatrixFOV(vfov, aspect, CAMERA_NEAR_M, camera_far(self.world))
        renderer = pb.ER_BULLET_HARDWARE_OPENGL if self.gui else pb.ER_TINY_RENDERER
        _, _, rgba, _, _ = bc.getCameraImage(
            cam.width,
            cam.height,
            viewMatrix=view,
            projectionMatrix=proj,
            renderer=renderer,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            # Explicit lighting: pybullet keeps the last call's shadow setting when it is left
            # out, and shadows add much to the TinyRenderer's cost per image.
            shadow=0,
            lightDirection=LIGHT_DIRECTION,
            lightAmbientCoeff=LIGHT_COEFFS[0],
            lightDiffuseCoeff=LIGHT_COEFFS[1],
            lightSpecularCoeff=LIGHT_COEFFS[2],
        )
        image = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)
        return np.ascontiguousarray(image[:, :, :3])

"""The message types: small dataclasses for what the runtime and the bridge exchange, one per
ROS 2 message (``ROS_TYPE``), and the errors of the codec. No conversion here: the wire format
is :mod:`pew_runtime.wire.codec`'s."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any, ClassVar, TypeVar

import numpy as np

from pew_runtime.contract.spec import Spec

WHEEL_JOINT_NAMES: tuple[str, str] = ("wheel_left_joint", "wheel_right_joint")

# 8-bit image encodings we can lay out as (H, W, C); anything else is not an image the PEW model
# could ever use, so decoding it is an error rather than a silent reinterpretation.
IMAGE_CHANNELS: dict[str, int] = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8UC1": 1,
    "8UC3": 3,
    "8UC4": 4,
}


class MessageError(ValueError):
    """A message cannot be encoded or decoded."""


class DecodeError(MessageError):
    """Bytes that are not a valid message of the requested kind (garbage, truncated, wrong size)."""


class EncodeError(MessageError):
    """A message whose fields cannot be put on the wire (wrong dtype/shape, out of range)."""


# ----------------------------------------------------------------------------------------------
# Dataclasses
# ----------------------------------------------------------------------------------------------


class _ArrayEq:
    """Field-wise ``==`` that also works for numpy fields (the dataclass default would raise)."""

    __hash__ = None  # type: ignore[assignment]  # mutable, like the dataclass default with eq

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _field_equal(getattr(self, f.name), getattr(other, f.name))
            for f in fields(self)  # type: ignore[arg-type]
        )


def _field_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def _empty_f32() -> np.ndarray:
    return np.zeros(0, dtype=np.float32)


@dataclass(eq=False)
class Scan(_ArrayEq):
    """sensor_msgs/msg/LaserScan. Beam ``i`` points at ``angle_min + i * angle_increment``."""

    ROS_TYPE: ClassVar[str] = "sensor_msgs/msg/LaserScan"

    stamp: float
    ranges: np.ndarray  # (beams,) float32, m; inf/NaN = no return (REP 117)
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    frame_id: str = "base_link"
    scan_time: float = 0.0
    time_increment: float = 0.0
    intensities: np.ndarray = field(default_factory=_empty_f32)

    @property
    def angle_max(self) -> float:
        """Angle of the last beam. Derived, not stored: ROS defines beam angles from
        ``angle_min`` and ``angle_increment``, and drivers disagree on what they put here."""
        return self.angle_min + (len(self.ranges) - 1) * self.angle_increment

    @classmethod
    def for_spec(
        cls, stamp: float, ranges: np.ndarray, spec: Spec, frame_id: str = "base_link"
    ) -> Scan:
        """A scan laid out as the spec's lidar (what the sim bridge publishes).

        Float fields are rounded to float32 here, as the wire will, so the sent scan compares
        equal to the received one.
        """
        lidar = spec.lidar
        return cls(
            stamp=stamp,
            ranges=np.asarray(ranges, dtype=np.float32),
            angle_min=_f32(lidar.angle_min),
            angle_increment=_f32(lidar.angle_increment),
            range_min=_f32(lidar.range_min),
            range_max=_f32(lidar.range_max),
            frame_id=frame_id,
            scan_time=_f32(1.0 / lidar.rate_hz),
        )


@dataclass(eq=False)
class Image(_ArrayEq):
    """sensor_msgs/msg/Image with 8-bit channels; ``data`` is (height, width, channels) uint8."""

    ROS_TYPE: ClassVar[str] = "sensor_msgs/msg/Image"

    stamp: float
    data: np.ndarray
    encoding: str = "rgb8"
    frame_id: str = "camera"

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])


@dataclass(eq=False)
class CompressedImage(_ArrayEq):
    """sensor_msgs/msg/CompressedImage: one JPEG or PNG file as ``data`` (bytes,) uint8;
    ``format`` as image_transport writes it ("jpeg", "bgr8; jpeg compressed bgr8", "png")."""

    ROS_TYPE: ClassVar[str] = "sensor_msgs/msg/CompressedImage"

    stamp: float
    data: np.ndarray
    format: str = "jpeg"
    frame_id: str = "camera"


@dataclass(eq=False)
class Odometry(_ArrayEq):
    """nav_msgs/msg/Odometry reduced to the plane: pose (x, y, yaw) in ``frame_id``, twist
    (vx, vy, wz) in ``child_frame_id``. On the wire yaw is a quaternion about z."""

    ROS_TYPE: ClassVar[str] = "nav_msgs/msg/Odometry"

    stamp: float
    x: float
    y: float
    yaw: float
    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass(eq=False)
class GoalPose(_ArrayEq):
    """geometry_msgs/msg/PoseStamped: the navigation goal, in the odom frame."""

    ROS_TYPE: ClassVar[str] = "geometry_msgs/msg/PoseStamped"

    stamp: float
    x: float
    y: float
    yaw: float = 0.0
    frame_id: str = "odom"


@dataclass(eq=False)
class WheelCommand(_ArrayEq):
    """sensor_msgs/msg/JointState carrying left/right wheel velocity in rad/s.

    ``stamp`` is the stamp of the scan this command answers, so the robot (and the lockstep sim)
    can tell which observation produced it and measure end-to-end latency.
    """

    ROS_TYPE: ClassVar[str] = "sensor_msgs/msg/JointState"

    stamp: float
    left: float
    right: float
    frame_id: str = ""

    @property
    def names(self) -> tuple[str, str]:
        return WHEEL_JOINT_NAMES

    @property
    def velocity(self) -> tuple[float, float]:
        return (self.left, self.right)


@dataclass(eq=False)
class Twist(_ArrayEq):
    """geometry_msgs/msg/Twist: body velocity (m/s, rad/s); a diff drive uses vx and wz."""

    ROS_TYPE: ClassVar[str] = "geometry_msgs/msg/Twist"

    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    wx: float = 0.0
    wy: float = 0.0
    wz: float = 0.0


@dataclass(eq=False)
class TwistStamped(_ArrayEq):
    """geometry_msgs/msg/TwistStamped: a Twist with a header (what Jazzy's diff_drive_controller
    takes on ``cmd_vel``); ``stamp`` is the scan the command answers, as for ``cmd_wheels``."""

    ROS_TYPE: ClassVar[str] = "geometry_msgs/msg/TwistStamped"

    stamp: float
    vx: float = 0.0
    wz: float = 0.0
    frame_id: str = "base_link"
    vy: float = 0.0
    vz: float = 0.0
    wx: float = 0.0
    wy: float = 0.0


@dataclass(eq=False)
class Transform(_ArrayEq):
    """geometry_msgs/msg/TransformStamped reduced to the plane: ``child_frame_id``'s pose
    (x, y, yaw) in ``frame_id``; ``z`` kept for completeness (a lidar's mount height)."""

    stamp: float
    frame_id: str
    child_frame_id: str
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    z: float = 0.0


@dataclass(eq=False)
class TFMessage(_ArrayEq):
    """tf2_msgs/msg/TFMessage: what ``tf`` and ``tf_static`` carry."""

    ROS_TYPE: ClassVar[str] = "tf2_msgs/msg/TFMessage"

    transforms: list[Transform] = field(default_factory=list)


@dataclass(eq=False)
class Subgoal(_ArrayEq):
    """geometry_msgs/msg/PointStamped: the subgoal the HL policy chose."""

    ROS_TYPE: ClassVar[str] = "geometry_msgs/msg/PointStamped"

    stamp: float
    x: float
    y: float
    z: float = 0.0
    frame_id: str = "odom"


@dataclass(eq=False)
class PewValues(_ArrayEq):
    """std_msgs/msg/Float32MultiArray: the PEW model's output, (9, 5) float32 with one layout
    dimension per axis so a generic ROS tool can reshape it."""

    ROS_TYPE: ClassVar[str] = "std_msgs/msg/Float32MultiArray"

    values: np.ndarray
    labels: tuple[str, ...] = ("subgoal", "value")


class DiagnosticLevel(IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


@dataclass(eq=False)
class DiagnosticStatus(_ArrayEq):
    """One diagnostic_msgs/msg/DiagnosticStatus; ``values`` are its KeyValue pairs."""

    name: str
    level: int = DiagnosticLevel.OK
    message: str = ""
    hardware_id: str = ""
    values: dict[str, str] = field(default_factory=dict)


@dataclass(eq=False)
class Diagnostics(_ArrayEq):
    """diagnostic_msgs/msg/DiagnosticArray: rates, jitter, overruns, latencies, stale counts."""

    ROS_TYPE: ClassVar[str] = "diagnostic_msgs/msg/DiagnosticArray"

    stamp: float
    status: list[DiagnosticStatus] = field(default_factory=list)


@dataclass(eq=False)
class Clock(_ArrayEq):
    """rosgraph_msgs/msg/Clock: the sim bridge's simulated time."""

    ROS_TYPE: ClassVar[str] = "rosgraph_msgs/msg/Clock"

    stamp: float


Message = (
    Scan
    | Image
    | CompressedImage
    | Odometry
    | GoalPose
    | WheelCommand
    | Twist
    | TwistStamped
    | TFMessage
    | Subgoal
    | PewValues
    | Diagnostics
    | Clock
)
M = TypeVar("M")  # one of the message dataclasses above


def _f32(value: float) -> float:
    """What a float32 wire field gives back, so decoded fields compare equal to what was sent."""
    return float(np.float32(value))

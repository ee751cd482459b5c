"""What the runtime and the bridge exchange, as typed dataclasses, and their ROS 2 CDR codec.

Every payload on the wire is a ROS 2 message in CDR (docs/design.md section 6), so a ROS 2
robot behind zenoh-bridge-ros2dds or rmw_zenoh, ROS tools and rosbag2/MCAP recordings understand
it. The
byte-level work is done by the maintained ``rosbags`` typestore; this module maps between the
ROS field layout and small dataclasses the runtime reads. The exception is the control path's
hot operations (decode LaserScan, Odometry and Image, encode the JointState command):
:mod:`pew_runtime.cdr_fast` lays them out by hand, byte-identical to rosbags (tested), because
rosbags' generic path cost most of the runtime's latency budget; rosbags stays the reference
and takes every message the fast path does not.

* ``encode(msg) -> bytes`` and ``decode(Kind, data) -> Kind`` are the whole codec API.
* ``decode`` raises :class:`DecodeError` and nothing else, whatever bytes it is given: a robot
  sending garbage must be counted and reported, never crash a control loop.
* Decoded numpy arrays are zero-copy views into the payload, read-only when it is ``bytes``
  (copy to modify).
* Stamps are float seconds; on the wire they are ``builtin_interfaces/Time`` (sec, nanosec).
  A stamp on the nanosecond grid below ~4e6 s (sim time) round-trips exactly; ``wire_stamp``
  snaps any other float to what the receiver will see. Epoch stamps (~1.7e9 s) lose up to
  ~120 ns to float64 resolution on the first conversion and are stable after it, so compare
  stamps as decoded floats, not as the (sec, nanosec) a ROS driver sent.

Key expressions (``keys()``) live here too, next to the message types they carry, so tools that
never open a zenoh session (recorders, tests) can name topics.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any, ClassVar, TypeVar

import numpy as np
from rosbags.typesys import Stores, get_typestore

from pew_runtime.spec import Spec

# These message definitions have not changed across ROS 2 distros, so any distro's store gives
# the same CDR; Humble is the long-term release most robots run.
TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
_T = TYPESTORE.types
_Time = _T["builtin_interfaces/msg/Time"]
_Header = _T["std_msgs/msg/Header"]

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

_INT32_MAX = 2**31 - 1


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
    frame_id: str = "base_scan"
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
        cls, stamp: float, ranges: np.ndarray, spec: Spec, frame_id: str = "base_scan"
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

# ----------------------------------------------------------------------------------------------
# Stamps and small geometry
# ----------------------------------------------------------------------------------------------


def stamp_to_time(stamp: float) -> tuple[int, int]:
    """Float seconds -> (sec, nanosec) with 0 <= nanosec < 1e9, as builtin_interfaces/Time."""
    if not math.isfinite(stamp):
        raise EncodeError(f"stamp must be finite, got {stamp}")
    sec = math.floor(stamp)
    nanosec = round((stamp - sec) * 1e9)  # exact subtraction: stamp and floor(stamp) are close
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    if not -_INT32_MAX - 1 <= sec <= _INT32_MAX:
        raise EncodeError(f"stamp {stamp} s does not fit builtin_interfaces/Time (int32 sec)")
    return sec, nanosec


def time_to_stamp(sec: int, nanosec: int) -> float:
    """(sec, nanosec) -> float seconds, the nearest float (Python's int / int rounds correctly)."""
    return (sec * 1_000_000_000 + nanosec) / 1_000_000_000


def wire_stamp(stamp: float) -> float:
    """The stamp a receiver decodes for ``stamp``: snapped to whole nanoseconds.

    Keep this, not the raw float, when a reply's stamp must match what was sent (a sim time
    accumulated as ``t += 0.1`` is 0.30000000000000004, which comes back as 0.3).
    """
    return time_to_stamp(*stamp_to_time(stamp))


def _header(stamp: float, frame_id: str) -> Any:
    sec, nanosec = stamp_to_time(stamp)
    return _Header(stamp=_Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _stamp(header: Any) -> float:
    return time_to_stamp(header.stamp.sec, header.stamp.nanosec)


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Heading of any quaternion (the z-axis Euler angle), so a tilted robot still reads right.

    NaN when a component is not finite: ``atan2(inf, -inf)`` would otherwise read a broken
    orientation as a plausible 135 degrees, which validation could not tell from a real one."""
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(w)):
        return math.nan
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _pose(x: float, y: float, yaw: float) -> Any:
    qx, qy, qz, qw = yaw_to_quaternion(yaw)
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=_T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def _yaw_of(pose: Any) -> float:
    q = pose.orientation
    return quaternion_to_yaw(q.x, q.y, q.z, q.w)


def _vector3(x: float, y: float, z: float) -> Any:
    return _T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def _f32(value: float) -> float:
    """What a float32 wire field gives back, so decoded fields compare equal to what was sent."""
    return float(np.float32(value))


# ----------------------------------------------------------------------------------------------
# Per-type conversion between dataclasses and rosbags message objects
# ----------------------------------------------------------------------------------------------


def _as_array(value: Any, dtype: type, name: str, ndim: int | None = None) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype != dtype and not np.can_cast(arr.dtype, dtype, casting="same_kind"):
        raise EncodeError(f"{name} must be {np.dtype(dtype).name}, got {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise EncodeError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=dtype)


def _scan_to_ros(m: Scan) -> Any:
    ranges = _as_array(m.ranges, np.float32, "Scan.ranges", ndim=1)
    return _T[Scan.ROS_TYPE](
        header=_header(m.stamp, m.frame_id),
        angle_min=m.angle_min,
        angle_max=m.angle_max,
        angle_increment=m.angle_increment,
        time_increment=m.time_increment,
        scan_time=m.scan_time,
        range_min=m.range_min,
        range_max=m.range_max,
        ranges=ranges,
        intensities=_as_array(m.intensities, np.float32, "Scan.intensities", ndim=1),
    )


def _scan_from_ros(r: Any) -> Scan:
    # angle_max is not read back: it is redundant with angle_min/increment/len(ranges).
    return Scan(
        stamp=_stamp(r.header),
        ranges=r.ranges,
        angle_min=r.angle_min,
        angle_increment=r.angle_increment,
        range_min=r.range_min,
        range_max=r.range_max,
        frame_id=r.header.frame_id,
        scan_time=r.scan_time,
        time_increment=r.time_increment,
        intensities=r.intensities,
    )


def _image_to_ros(m: Image) -> Any:
    channels = IMAGE_CHANNELS.get(m.encoding)
    if channels is None:
        supported = ", ".join(IMAGE_CHANNELS)
        raise EncodeError(f"unsupported image encoding {m.encoding!r}; use one of {supported}")
    data = np.asarray(m.data)
    if data.ndim == 2 and channels == 1:
        data = data[:, :, None]
    if data.dtype != np.uint8 or data.ndim != 3 or data.shape[2] != channels:
        raise EncodeError(
            f"Image.data must be (H, W, {channels}) uint8 for {m.encoding}, "
            f"got {data.shape} {data.dtype}"
        )
    height, width = data.shape[:2]
    return _T[Image.ROS_TYPE](
        header=_header(m.stamp, m.frame_id),
        height=height,
        width=width,
        encoding=m.encoding,
        is_bigendian=0,
        step=width * channels,
        data=np.ascontiguousarray(data).reshape(-1),
    )


def _image_from_ros(r: Any) -> Image:
    channels = IMAGE_CHANNELS.get(r.encoding)
    if channels is None:
        supported = ", ".join(IMAGE_CHANNELS)
        raise DecodeError(f"unsupported image encoding {r.encoding!r} (supported: {supported})")
    height, width, step = r.height, r.width, r.step
    if step < width * channels:
        raise DecodeError(f"image step {step} < width {width} * {channels} channels")
    if len(r.data) != height * step:
        raise DecodeError(
            f"image data is {len(r.data)} bytes, height {height} * step {step} = {height * step}"
        )
    # Rows may be padded (step > width * channels); the slice drops the padding without a copy.
    rows = r.data.reshape(height, step)[:, : width * channels]
    return Image(
        stamp=_stamp(r.header),
        data=rows.reshape(height, width, channels),
        encoding=r.encoding,
        frame_id=r.header.frame_id,
    )


def _odometry_to_ros(m: Odometry) -> Any:
    zeros36 = np.zeros(36, dtype=np.float64)
    return _T[Odometry.ROS_TYPE](
        header=_header(m.stamp, m.frame_id),
        child_frame_id=m.child_frame_id,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(m.x, m.y, m.yaw), covariance=zeros36
        ),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](
            twist=_T["geometry_msgs/msg/Twist"](
                linear=_vector3(m.vx, m.vy, 0.0), angular=_vector3(0.0, 0.0, m.wz)
            ),
            covariance=zeros36,
        ),
    )


def _odometry_from_ros(r: Any) -> Odometry:
    pose, twist = r.pose.pose, r.twist.twist
    return Odometry(
        stamp=_stamp(r.header),
        x=pose.position.x,
        y=pose.position.y,
        yaw=_yaw_of(pose),
        vx=twist.linear.x,
        vy=twist.linear.y,
        wz=twist.angular.z,
        frame_id=r.header.frame_id,
        child_frame_id=r.child_frame_id,
    )


def _goal_to_ros(m: GoalPose) -> Any:
    return _T[GoalPose.ROS_TYPE](header=_header(m.stamp, m.frame_id), pose=_pose(m.x, m.y, m.yaw))


def _goal_from_ros(r: Any) -> GoalPose:
    p = r.pose
    return GoalPose(
        stamp=_stamp(r.header),
        x=p.position.x,
        y=p.position.y,
        yaw=_yaw_of(p),
        frame_id=r.header.frame_id,
    )


def _wheels_to_ros(m: WheelCommand) -> Any:
    return _T[WheelCommand.ROS_TYPE](
        header=_header(m.stamp, m.frame_id),
        name=list(WHEEL_JOINT_NAMES),
        position=np.zeros(0, dtype=np.float64),
        velocity=np.array([m.left, m.right], dtype=np.float64),
        effort=np.zeros(0, dtype=np.float64),
    )


def _wheels_from_ros(r: Any) -> WheelCommand:
    # Joints are looked up by name, never by position: a ROS JointState may list them in any
    # order, and driving the wrong wheel is the one mistake this decoder must not make.
    names = list(r.name)
    if len(r.velocity) != len(names):
        raise DecodeError(f"JointState has {len(names)} names but {len(r.velocity)} velocities")
    missing = [n for n in WHEEL_JOINT_NAMES if n not in names]
    if missing:
        raise DecodeError(f"JointState lacks joint(s) {missing}; has {names}")
    velocity = {n: float(v) for n, v in zip(names, r.velocity, strict=True)}
    return WheelCommand(
        stamp=_stamp(r.header),
        left=velocity[WHEEL_JOINT_NAMES[0]],
        right=velocity[WHEEL_JOINT_NAMES[1]],
        frame_id=r.header.frame_id,
    )


def _twist_to_ros(m: Twist) -> Any:
    return _T[Twist.ROS_TYPE](linear=_vector3(m.vx, m.vy, m.vz), angular=_vector3(m.wx, m.wy, m.wz))


def _twist_from_ros(r: Any) -> Twist:
    lin, ang = r.linear, r.angular
    return Twist(vx=lin.x, vy=lin.y, vz=lin.z, wx=ang.x, wy=ang.y, wz=ang.z)


def _twist_stamped_to_ros(m: TwistStamped) -> Any:
    twist = _T[Twist.ROS_TYPE](
        linear=_vector3(m.vx, m.vy, m.vz), angular=_vector3(m.wx, m.wy, m.wz)
    )
    return _T[TwistStamped.ROS_TYPE](header=_header(m.stamp, m.frame_id), twist=twist)


def _twist_stamped_from_ros(r: Any) -> TwistStamped:
    lin, ang = r.twist.linear, r.twist.angular
    return TwistStamped(
        stamp=_stamp(r.header),
        vx=lin.x,
        wz=ang.z,
        frame_id=r.header.frame_id,
        vy=lin.y,
        vz=lin.z,
        wx=ang.x,
        wy=ang.y,
    )


def _tf_to_ros(m: TFMessage) -> Any:
    out = []
    for t in m.transforms:
        qx, qy, qz, qw = yaw_to_quaternion(t.yaw)
        transform = _T["geometry_msgs/msg/Transform"](
            translation=_vector3(t.x, t.y, t.z),
            rotation=_T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )
        out.append(
            _T["geometry_msgs/msg/TransformStamped"](
                header=_header(t.stamp, t.frame_id),
                child_frame_id=t.child_frame_id,
                transform=transform,
            )
        )
    return _T[TFMessage.ROS_TYPE](transforms=out)


def _tf_from_ros(r: Any) -> TFMessage:
    out = []
    for t in r.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        out.append(
            Transform(
                stamp=_stamp(t.header),
                frame_id=t.header.frame_id,
                child_frame_id=t.child_frame_id,
                x=tr.x,
                y=tr.y,
                yaw=quaternion_to_yaw(q.x, q.y, q.z, q.w),
                z=tr.z,
            )
        )
    return TFMessage(transforms=out)


def _subgoal_to_ros(m: Subgoal) -> Any:
    point = _T["geometry_msgs/msg/Point"](x=m.x, y=m.y, z=m.z)
    return _T[Subgoal.ROS_TYPE](header=_header(m.stamp, m.frame_id), point=point)


def _subgoal_from_ros(r: Any) -> Subgoal:
    p = r.point
    return Subgoal(stamp=_stamp(r.header), x=p.x, y=p.y, z=p.z, frame_id=r.header.frame_id)


def _pew_to_ros(m: PewValues) -> Any:
    values = _as_array(m.values, np.float32, "PewValues.values")
    if len(m.labels) != values.ndim:
        raise EncodeError(f"PewValues has {values.ndim} axes but labels {m.labels}")
    dim_cls = _T["std_msgs/msg/MultiArrayDimension"]
    # ROS convention: stride[i] is the element count of one step along axis i and everything
    # inner to it, so dim[0].stride == len(data).
    strides = [int(np.prod(values.shape[i:])) for i in range(values.ndim)]
    dims = [
        dim_cls(label=label, size=size, stride=stride)
        for label, size, stride in zip(m.labels, values.shape, strides, strict=True)
    ]
    layout = _T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0)
    return _T[PewValues.ROS_TYPE](layout=layout, data=values.reshape(-1))


def _pew_from_ros(r: Any) -> PewValues:
    dims = r.layout.dim
    data = r.data[r.layout.data_offset :]
    shape = tuple(int(d.size) for d in dims) or (len(data),)
    if math.prod(shape) != len(data):
        raise DecodeError(
            f"Float32MultiArray layout {shape} needs {math.prod(shape)} values, has {len(data)}"
        )
    labels = tuple(d.label for d in dims) or ("value",)
    return PewValues(values=data.reshape(shape), labels=labels)


def _diagnostics_to_ros(m: Diagnostics) -> Any:
    status_cls, kv_cls = (
        _T["diagnostic_msgs/msg/DiagnosticStatus"],
        _T["diagnostic_msgs/msg/KeyValue"],
    )
    return _T[Diagnostics.ROS_TYPE](
        header=_header(m.stamp, ""),
        status=[
            status_cls(
                level=int(s.level),
                name=s.name,
                message=s.message,
                hardware_id=s.hardware_id,
                # ROS values are strings; str() lets callers hand over rates and counts as-is.
                values=[kv_cls(key=str(k), value=str(v)) for k, v in s.values.items()],
            )
            for s in m.status
        ],
    )


def _diagnostics_from_ros(r: Any) -> Diagnostics:
    status = [
        DiagnosticStatus(
            name=s.name,
            level=int(s.level),
            message=s.message,
            hardware_id=s.hardware_id,
            values={kv.key: kv.value for kv in s.values},
        )
        for s in r.status
    ]
    return Diagnostics(stamp=_stamp(r.header), status=status)


def _clock_to_ros(m: Clock) -> Any:
    sec, nanosec = stamp_to_time(m.stamp)
    return _T[Clock.ROS_TYPE](clock=_Time(sec=sec, nanosec=nanosec))


def _clock_from_ros(r: Any) -> Clock:
    return Clock(stamp=time_to_stamp(r.clock.sec, r.clock.nanosec))


@dataclass(frozen=True)
class _Codec:
    to_ros: Callable[[Any], Any]
    from_ros: Callable[[Any], Any]


_CODECS: dict[type, _Codec] = {
    Scan: _Codec(_scan_to_ros, _scan_from_ros),
    Image: _Codec(_image_to_ros, _image_from_ros),
    Odometry: _Codec(_odometry_to_ros, _odometry_from_ros),
    GoalPose: _Codec(_goal_to_ros, _goal_from_ros),
    WheelCommand: _Codec(_wheels_to_ros, _wheels_from_ros),
    Twist: _Codec(_twist_to_ros, _twist_from_ros),
    TwistStamped: _Codec(_twist_stamped_to_ros, _twist_stamped_from_ros),
    TFMessage: _Codec(_tf_to_ros, _tf_from_ros),
    Subgoal: _Codec(_subgoal_to_ros, _subgoal_from_ros),
    PewValues: _Codec(_pew_to_ros, _pew_from_ros),
    Diagnostics: _Codec(_diagnostics_to_ros, _diagnostics_from_ros),
    Clock: _Codec(_clock_to_ros, _clock_from_ros),
}

MESSAGE_TYPES: tuple[type, ...] = tuple(_CODECS)


def _codec(kind: type) -> _Codec:
    try:
        return _CODECS[kind]
    except KeyError:
        raise TypeError(f"{kind!r} is not a pew-nav message type") from None


# ----------------------------------------------------------------------------------------------
# Public codec
# ----------------------------------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    """Message dataclass -> CDR bytes (little endian, with the 4-byte encapsulation header)."""
    # Hot types first take a hand-laid path (cdr_fast) with byte-identical output; anything it
    # does not take (None or an exception) goes through rosbags, which decides EncodeError.
    fast = cdr_fast.ENCODERS.get(type(msg))
    if fast is not None:
        try:
            out = fast(msg)
        except Exception:
            out = None
        if out is not None:
            return out
    codec = _codec(type(msg))
    ros_type = type(msg).ROS_TYPE
    try:
        return bytes(TYPESTORE.serialize_cdr(codec.to_ros(msg), ros_type, little_endian=True))
    except EncodeError:
        raise
    except Exception as exc:  # struct.error on out-of-range ints, TypeError on wrong field types
        raise EncodeError(f"cannot encode {type(msg).__name__} as {ros_type}: {exc}") from exc


def decode(kind: type[M], data: bytes | bytearray | memoryview) -> M:
    """CDR bytes -> ``kind`` instance. Raises :class:`DecodeError`, and only that, on bad bytes."""
    # Hot types first take a hand-laid path (cdr_fast) that gives the same message; bytes it
    # does not take (None or an exception: big endian, bad or odd input) go through rosbags,
    # which decides DecodeError exactly as before.
    fast = cdr_fast.DECODERS.get(kind)
    if fast is not None and (type(data) is bytes or type(data) is bytearray):
        try:
            msg = fast(data)
        except Exception:
            msg = None
        if msg is not None:
            return msg
    codec = _codec(kind)
    try:
        view = memoryview(data)  # slicing a memoryview copies nothing (an image is 49 KB)
        ros = TYPESTORE.deserialize_cdr(view, kind.ROS_TYPE)
        return codec.from_ros(ros)
    except DecodeError:
        raise
    except Exception as exc:  # the contract is DecodeError for *any* bad input
        size = len(data) if hasattr(data, "__len__") else "?"
        raise DecodeError(
            f"cannot decode {kind.__name__} ({kind.ROS_TYPE}) from {size} bytes: {exc}"
        ) from exc


# ----------------------------------------------------------------------------------------------
# Validation against the spec (problems the runtime counts and reports, never crashes on)
# ----------------------------------------------------------------------------------------------

_ANGLE_TOL = 1e-4  # rad; float32 wire fields carry ~1e-7 relative error, drivers round too

# Physical bounds of input fields (docs/reliability.md, "Input bounds"). A value outside them is
# no measurement of the spec's robot: the message is refused (counted and reported) instead of
# reaching a policy, whose output on such input is undefined (NaN, or full speed).
MAX_POSITION_M = 1e5  # |x|, |y| of odometry and goals: 100 km covers any odom frame
MAX_RANGE_M = 1e3  # a scan's range_max: no lidar measures farther
# Odometry twist up to this multiple of what the spec's wheels can do: a margin for slip and
# sensor noise; beyond it the reading is wrong (the LL was trained on wheel speeds within limit).
TWIST_MARGIN = 1.5
# scan_time and the whole sweep (beams * |time_increment|) at most this many lidar periods.
MAX_SCAN_PERIODS = 10.0


def validate_stamp(stamp: float) -> list[str]:
    """A stamp a reply can carry: finite and inside builtin_interfaces/Time's int32 seconds.

    ``sec = 2**31 - 1, nanosec = 999999999`` is a legal Time whose float rounds up to 2**31 s,
    which no Time can hold: a command answering it could not be sent. Such a message is
    refused at input, so no output ever echoes it.
    """
    try:
        stamp_to_time(stamp)
    except EncodeError as exc:
        return [f"stamp cannot be carried: {exc}"]
    return []


def _outside(value: float, lo: float, hi: float) -> bool:
    """Not in [lo, hi]; NaN is outside (every comparison with NaN is False)."""
    return not lo <= value <= hi


def validate_scan(scan: Scan, spec: Spec) -> list[str]:
    """Reasons this scan cannot be fed to the policies as the spec's lidar; empty if fine.

    Individual inf/NaN beams are not problems (REP 117 "no return"; the observation code maps
    them to range_max), but a scan with no finite beam at all is a dead sensor. Every float
    field is checked for non-finite values and physical bounds (comparisons are written so
    that NaN fails them). Intensities are never read: only their count is checked.
    """
    lidar, problems = spec.lidar, []
    n = len(scan.ranges)
    if n != lidar.beams:
        problems.append(f"scan has {n} beams, spec expects {lidar.beams}")
    if not abs(scan.angle_min - lidar.angle_min) <= _ANGLE_TOL:
        problems.append(f"scan angle_min {scan.angle_min:.6f} != spec {lidar.angle_min:.6f} rad")
    if not abs(scan.angle_increment - lidar.angle_increment) <= _ANGLE_TOL / max(lidar.beams, 1):
        problems.append(
            f"scan angle_increment {scan.angle_increment:.7f} != spec "
            f"{lidar.angle_increment:.7f} rad"
        )
    if _outside(scan.range_min, 0.0, lidar.range_max):
        problems.append(f"scan range_min {scan.range_min} outside [0, {lidar.range_max}] m")
    if _outside(scan.range_max, max(scan.range_min, lidar.range_min), MAX_RANGE_M):
        problems.append(f"scan range_max {scan.range_max} outside (range_min, {MAX_RANGE_M:g}] m")
    sweep_s = MAX_SCAN_PERIODS / lidar.rate_hz
    if _outside(scan.scan_time, 0.0, sweep_s):
        problems.append(f"scan scan_time {scan.scan_time} outside [0, {sweep_s:g}] s")
    if _outside(abs(scan.time_increment) * max(n, 1), 0.0, sweep_s):
        problems.append(f"scan time_increment {scan.time_increment} s: sweep beyond {sweep_s:g} s")
    if len(scan.intensities) not in (0, n):
        problems.append(f"scan has {len(scan.intensities)} intensities for {n} ranges")
    ranges = np.asarray(scan.ranges)
    # The usual scan, every beam >= 0 and one at least finite, in one pass: min() is finite
    # and >= 0 exactly then (NaN propagates through min; +inf beams are allowed).
    if n and 0.0 <= float(ranges.min()) < math.inf:
        return problems
    finite = np.isfinite(ranges)
    if n and not finite.any():
        problems.append("scan has no finite range (sensor dead or blocked)")
    negative = int(np.count_nonzero(ranges[finite] < 0))
    if negative:
        problems.append(f"scan has {negative} negative ranges")
    return problems


def validate_image(image: Image, spec: Spec) -> list[str]:
    """Reasons this image is not what the PEW model was trained on; empty if fine."""
    camera, problems = spec.camera, []
    if image.encoding != "rgb8":
        problems.append(f"image encoding {image.encoding!r}, expected 'rgb8'")
    if (image.height, image.width) != (camera.height, camera.width):
        problems.append(
            f"image is {image.width}x{image.height}, spec expects {camera.width}x{camera.height}"
        )
    return problems


def validate_odometry(odom: Odometry, spec: Spec | None = None) -> list[str]:
    """Non-finite or out-of-bounds pose or twist fields; empty if fine.

    With ``spec``, a twist beyond :data:`TWIST_MARGIN` times what the spec's robot can do is
    refused: it is no reading of this robot, and the LL (which sees the wheel speeds) was
    never trained on it.
    """
    bad = [n for n in ("x", "y", "yaw", "vx", "vy", "wz") if not math.isfinite(getattr(odom, n))]
    if bad:
        return [f"odometry {', '.join(bad)} not finite"]
    problems = []
    far = [n for n in ("x", "y") if _outside(getattr(odom, n), -MAX_POSITION_M, MAX_POSITION_M)]
    if far:
        problems.append(f"odometry {', '.join(far)} beyond {MAX_POSITION_M:g} m")
    if spec is not None:
        v_max = TWIST_MARGIN * spec.robot.max_linear_speed
        w_max = TWIST_MARGIN * spec.robot.max_angular_speed
        if math.hypot(odom.vx, odom.vy) > v_max:
            problems.append(
                f"odometry speed {math.hypot(odom.vx, odom.vy):.3g} m/s beyond {v_max:.3g} m/s "
                f"({TWIST_MARGIN:g} x the robot's top speed)"
            )
        if abs(odom.wz) > w_max:
            problems.append(
                f"odometry wz {odom.wz:.3g} rad/s beyond {w_max:.3g} rad/s "
                f"({TWIST_MARGIN:g} x the robot's top turn rate)"
            )
    return problems


def validate_goal(goal: GoalPose, odom_frame: str | None) -> list[str]:
    """A goal the runtime can drive to: finite, within bounds, in the odom frame (any frame
    when ``odom_frame`` is None: TF brings it into the odometry frame)."""
    problems = []
    if not (math.isfinite(goal.x) and math.isfinite(goal.y) and math.isfinite(goal.yaw)):
        problems.append("goal position or orientation not finite")
    elif _outside(goal.x, -MAX_POSITION_M, MAX_POSITION_M) or _outside(
        goal.y, -MAX_POSITION_M, MAX_POSITION_M
    ):
        problems.append(f"goal beyond {MAX_POSITION_M:g} m")
    if odom_frame is not None and goal.frame_id not in ("", odom_frame):
        problems.append(f"goal frame {goal.frame_id!r}, expected {odom_frame!r} (tf off)")
    return problems


# ----------------------------------------------------------------------------------------------
# Key expressions (zenoh-bridge-ros2dds style: the ROS topic name under a namespace)
# ----------------------------------------------------------------------------------------------

# ROS 2 name tokens: letters, digits, underscores, not starting with a digit. That also keeps
# zenoh's special characters (* $ ? #) and empty chunks out of every key.
_NS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

# attribute -> (topic under the namespace, payload type); the reset queryable has no payload.
TOPICS: dict[str, tuple[str, type | None]] = {
    "scan": ("scan", Scan),
    "image": ("camera/image_raw", Image),
    "odom": ("odom", Odometry),
    "goal": ("goal_pose", GoalPose),
    "cmd_wheels": ("cmd_wheels", WheelCommand),
    "cmd_vel": ("cmd_vel", Twist),
    "subgoal": ("pew/subgoal", Subgoal),
    "pew_values": ("pew/values", PewValues),
    "diagnostics": ("diagnostics", Diagnostics),
    "clock": ("clock", Clock),
    "tf": ("tf", TFMessage),  # remap to "/tf" where the robot's TF is not namespaced
    "tf_static": ("tf_static", TFMessage),
    "reset": ("sim/reset", None),  # the sim bridge's reset queryable
}


@dataclass(frozen=True)
class Keys:
    """Every key expression one robot uses."""

    namespace: str
    scan: str
    image: str
    odom: str
    goal: str
    cmd_wheels: str
    cmd_vel: str
    subgoal: str
    pew_values: str
    diagnostics: str
    clock: str
    tf: str
    tf_static: str
    reset: str

    def as_dict(self) -> dict[str, str]:
        return {name: getattr(self, name) for name in TOPICS}


def validate_namespace(ns: str) -> str:
    """Return ``ns`` if it is a usable namespace ("robot0", "fleet/robot0", or "" for none)."""
    if not isinstance(ns, str):
        raise ValueError(f"namespace must be a string, got {type(ns).__name__}")
    if ns == "":
        return ns  # no prefix: a plain ROS 2 robot behind zenoh-bridge-ros2dds without namespace
    if ns.startswith("/") or ns.endswith("/"):
        raise ValueError(f"namespace {ns!r} must not start or end with '/'")
    for token in ns.split("/"):
        if not _NS_TOKEN.fullmatch(token):
            raise ValueError(
                f"namespace {ns!r}: chunk {token!r} must be letters, digits and '_', not "
                "starting with a digit (no wildcards, no empty chunks)"
            )
    return ns


def validate_topic(name: str) -> str:
    """Return ``name`` if it is a usable topic remap: ROS name tokens split by '/', relative
    ("base_scan", "camera/color/image_raw") or absolute ("/tf": no namespace in front)."""
    if not isinstance(name, str) or name in ("", "/"):
        raise ValueError(f"topic must be a non-empty string, got {name!r}")
    try:
        validate_namespace(name.removeprefix("/"))
    except ValueError as exc:
        raise ValueError(f"topic {name!r}: {exc}".replace("namespace ", "name ")) from exc
    return name


def keys(ns: str = "robot0", remap: Mapping[str, str] | None = None) -> Keys:
    """Key expressions under namespace ``ns`` (see docs/design.md section 6).

    ``remap`` replaces the topic of an attribute (``{"scan": "base_scan"}``), as a ROS remap
    does: a relative name stays under the namespace, an absolute one ("/scan") does not.
    """
    ns = validate_namespace(ns)
    prefix = f"{ns}/" if ns else ""
    remap = dict(remap or {})
    unknown = sorted(set(remap) - set(TOPICS))
    if unknown:
        raise ValueError(f"cannot remap unknown topic(s) {unknown}; known: {', '.join(TOPICS)}")
    out = {}
    for name, (topic, _) in TOPICS.items():
        topic = validate_topic(remap.get(name, topic))
        out[name] = topic[1:] if topic.startswith("/") else prefix + topic
    return Keys(namespace=ns, **out)


# The hot-path codecs import the dataclasses above, so they are imported last (encode and decode
# only look them up when called).
from pew_runtime import cdr_fast  # noqa: E402

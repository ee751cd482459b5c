"""Conversion between the message dataclasses and the ``rosbags`` typestore's ROS 2 objects,
per type; rosbags does the CDR bytes (:mod:`pew_runtime.wire.codec`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from pew_runtime.wire.stamps import (
    quaternion_to_yaw,
    stamp_to_time,
    time_to_stamp,
    yaw_to_quaternion,
)
from pew_runtime.wire.types import (
    IMAGE_CHANNELS,
    WHEEL_JOINT_NAMES,
    Clock,
    CompressedImage,
    DecodeError,
    Diagnostics,
    DiagnosticStatus,
    EncodeError,
    GoalPose,
    Image,
    Odometry,
    PewValues,
    Scan,
    Subgoal,
    TFMessage,
    Transform,
    Twist,
    TwistStamped,
    WheelCommand,
)

# These message definitions have not changed across ROS 2 distros, so any distro's store gives
# the same CDR; Humble is the long-term release most robots run.
TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
_T = TYPESTORE.types
_Time = _T["builtin_interfaces/msg/Time"]
_Header = _T["std_msgs/msg/Header"]


def _header(stamp: float, frame_id: str) -> Any:
    sec, nanosec = stamp_to_time(stamp)
    return _Header(stamp=_Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def _stamp(header: Any) -> float:
    return time_to_stamp(header.stamp.sec, header.stamp.nanosec)


def _ros_pose(x: float, y: float, yaw: float) -> Any:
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


def _compressed_to_ros(m: CompressedImage) -> Any:
    return _T[CompressedImage.ROS_TYPE](
        header=_header(m.stamp, m.frame_id),
        format=m.format,
        data=_as_array(m.data, np.uint8, "CompressedImage.data", ndim=1),
    )


def _compressed_from_ros(r: Any) -> CompressedImage:
    return CompressedImage(
        stamp=_stamp(r.header), data=r.data, format=r.format, frame_id=r.header.frame_id
    )


def _odometry_to_ros(m: Odometry) -> Any:
    zeros36 = np.zeros(36, dtype=np.float64)
    return _T[Odometry.ROS_TYPE](
        header=_header(m.stamp, m.frame_id),
        child_frame_id=m.child_frame_id,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_ros_pose(m.x, m.y, m.yaw), covariance=zeros36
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
    return _T[GoalPose.ROS_TYPE](
        header=_header(m.stamp, m.frame_id), pose=_ros_pose(m.x, m.y, m.yaw)
    )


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
    CompressedImage: _Codec(_compressed_to_ros, _compressed_from_ros),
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


def codec_of(kind: type) -> _Codec:
    try:
        return _CODECS[kind]
    except KeyError:
        raise TypeError(f"{kind!r} is not a pew-nav message type") from None

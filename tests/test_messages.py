"""The CDR codec: round trips, agreement with an independent decoder, and garbage tolerance."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from helpers import IDS, SAMPLES
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import generate_dynamic

from pew_runtime.contract.spec import Spec
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.ros import MESSAGE_TYPES, TYPESTORE
from pew_runtime.wire.stamps import stamp_to_time, time_to_stamp, wire_stamp
from pew_runtime.wire.topics import keys, validate_namespace
from pew_runtime.wire.types import (
    WHEEL_JOINT_NAMES,
    Clock,
    CompressedImage,
    DecodeError,
    Diagnostics,
    EncodeError,
    GoalPose,
    Image,
    Odometry,
    PewValues,
    Scan,
    Subgoal,
    TFMessage,
    Twist,
    TwistStamped,
    WheelCommand,
)
from pew_runtime.wire.validate import validate_image, validate_odometry, validate_scan

SPEC = Spec()


def test_every_kind_has_a_sample() -> None:
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_round_trip(msg: Any) -> None:
    data = encode(msg)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little endian encapsulation
    assert decode(type(msg), data) == msg


# ----------------------------------------------------------------------------------------------
# An independent decoder: mcap_ros2's own CDR reader, driven by the ROS 2 .msg texts below
# (written from common_interfaces, not taken from rosbags), must read the same fields.
# ----------------------------------------------------------------------------------------------

MSG_TEXT = {
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform"
    ),
    "std_msgs/MultiArrayDimension": "string label\nuint32 size\nuint32 stride",
    "std_msgs/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset",
    "diagnostic_msgs/KeyValue": "string key\nstring value",
    "diagnostic_msgs/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
        "byte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values"
    ),
}
TOP_TEXT = {
    "sensor_msgs/msg/LaserScan": (
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n"
        "float32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\n"
        "float32[] ranges\nfloat32[] intensities"
    ),
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data"
    ),
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "nav_msgs/msg/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist"
    ),
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort"
    ),
    "geometry_msgs/msg/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/msg/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist",
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "geometry_msgs/msg/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point",
    "std_msgs/msg/Float32MultiArray": "std_msgs/MultiArrayLayout layout\nfloat32[] data",
    "diagnostic_msgs/msg/DiagnosticArray": (
        "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status"
    ),
    "rosgraph_msgs/msg/Clock": "builtin_interfaces/Time clock",
}


def independent_decode(ros_type: str, data: bytes) -> Any:
    sep = "\n" + "=" * 80 + "\n"
    deps = sep.join(f"MSG: {name}\n{text}" for name, text in MSG_TEXT.items())
    return generate_dynamic(ros_type, TOP_TEXT[ros_type] + sep + deps)[ros_type](data)


def stamp_of(header: Any) -> float:
    return time_to_stamp(header.stamp.sec, header.stamp.nanosec)


def f32(x: float) -> float:
    return float(np.float32(x))


def expected_fields(msg: Any) -> dict[str, Any]:
    """What the ROS fields must hold, derived from the dataclass by hand (not by messages.py)."""
    if isinstance(msg, Scan):
        return {
            "header.frame_id": msg.frame_id,
            "stamp": msg.stamp,
            "angle_min": msg.angle_min,
            "angle_max": f32(msg.angle_min + 359 * msg.angle_increment),
            "angle_increment": msg.angle_increment,
            "range_min": msg.range_min,
            "range_max": msg.range_max,
            "scan_time": msg.scan_time,
            "ranges": msg.ranges,
        }
    if isinstance(msg, Image):
        return {
            "stamp": msg.stamp,
            "height": 128,
            "width": 128,
            "encoding": "rgb8",
            "step": 384,
            "data": msg.data.reshape(-1),
        }
    if isinstance(msg, CompressedImage):
        return {"stamp": msg.stamp, "header.frame_id": "camera", "format": "png", "data": msg.data}
    if isinstance(msg, Odometry | GoalPose):
        half = msg.yaw / 2
        prefix = "pose.pose." if isinstance(msg, Odometry) else "pose."
        out = {
            "stamp": msg.stamp,
            "header.frame_id": msg.frame_id,
            prefix + "position.x": msg.x,
            prefix + "position.y": msg.y,
            prefix + "orientation.z": math.sin(half),
            prefix + "orientation.w": math.cos(half),
        }
        if isinstance(msg, Odometry):
            out |= {
                "child_frame_id": msg.child_frame_id,
                "twist.twist.linear.x": msg.vx,
                "twist.twist.angular.z": msg.wz,
            }
        return out
    if isinstance(msg, WheelCommand):
        return {"stamp": msg.stamp, "name": list(WHEEL_JOINT_NAMES), "velocity": [7.5, -3.25]}
    if isinstance(msg, Twist):
        return {"linear.x": msg.vx, "angular.z": msg.wz, "linear.y": 0.0}
    if isinstance(msg, TFMessage):
        return {
            "transforms.0.header.frame_id": "map",
            "transforms.0.child_frame_id": "odom",
            "transforms.0.transform.translation.x": 1.5,
            "transforms.0.transform.translation.y": -0.25,
            "transforms.0.transform.rotation.z": math.sin(0.25),
            "transforms.0.transform.rotation.w": math.cos(0.25),
            "transforms.1.child_frame_id": "base_scan",
            "transforms.1.transform.translation.z": 0.172,
            "transforms.1.header.stamp.nanosec": 500_000_000,
        }
    if isinstance(msg, TwistStamped):
        return {
            "stamp": msg.stamp,
            "header.frame_id": "base_link",
            "twist.linear.x": -0.125,
            "twist.angular.z": 0.5,
            "twist.linear.y": 0.0,
        }
    if isinstance(msg, Subgoal):
        return {"stamp": msg.stamp, "point.x": msg.x, "point.y": msg.y, "header.frame_id": "odom"}
    if isinstance(msg, PewValues):
        return {
            "layout.dim.0.label": "subgoal",
            "layout.dim.0.size": 9,
            "layout.dim.0.stride": 45,
            "layout.dim.1.label": "value",
            "layout.dim.1.size": 5,
            "layout.dim.1.stride": 5,
            "data": msg.values.reshape(-1),
        }
    if isinstance(msg, Diagnostics):
        return {
            "stamp": msg.stamp,
            "status.1.name": "pew_nav/watchdog",
            "status.1.level": 1,
            "status.1.hardware_id": "robot0",
            "status.1.values.0.key": "stale_scans",
            "status.1.values.1.value": "stopped",
        }
    assert isinstance(msg, Clock)
    return {"clock.sec": 8, "clock.nanosec": 125_000_000}


def lookup(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
    return obj


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_independent_decoder_agrees(msg: Any) -> None:
    ros = independent_decode(type(msg).ROS_TYPE, encode(msg))
    for path, want in expected_fields(msg).items():
        got = stamp_of(ros.header) if path == "stamp" else lookup(ros, path)
        if isinstance(want, np.ndarray | list):
            got = np.frombuffer(got, np.uint8) if isinstance(got, bytes) else np.asarray(got)
            np.testing.assert_array_equal(got, np.asarray(want), err_msg=path)
        elif isinstance(want, float):
            assert got == pytest.approx(want, rel=1e-12, abs=1e-12), path
        else:
            assert got == want, path


# ----------------------------------------------------------------------------------------------
# Bad bytes: DecodeError and nothing else
# ----------------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(MESSAGE_TYPES), data=st.binary(max_size=600))
def test_random_bytes_raise_decode_error_only(kind: type, data: bytes) -> None:
    try:
        decode(kind, data)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None)
@given(
    index=st.integers(0, len(SAMPLES) - 1),
    kind=st.sampled_from(MESSAGE_TYPES),
    edits=st.lists(st.tuples(st.integers(0, 2**20), st.integers(0, 255)), min_size=1, max_size=8),
)
def test_corrupted_messages_raise_decode_error_only(index: int, kind: type, edits: list) -> None:
    # Corrupting a valid message reaches deeper than random bytes: plausible headers, counts
    # and string lengths with wrong values.
    data = bytearray(encode(SAMPLES[index]))
    for pos, value in edits:
        data[pos % len(data)] = value
    try:
        out = decode(kind, bytes(data))
    except DecodeError:
        return
    assert isinstance(out, kind)


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_every_truncation_raises_decode_error(msg: Any) -> None:
    data = encode(msg)
    lengths = range(len(data)) if len(data) < 4000 else [*range(200), *range(4000, len(data), 997)]
    for n in lengths:
        with pytest.raises(DecodeError):
            decode(type(msg), data[:n])


def test_empty_and_non_bytes() -> None:
    with pytest.raises(DecodeError, match="Scan"):
        decode(Scan, b"")
    with pytest.raises(DecodeError):
        decode(Scan, None)  # type: ignore[arg-type]
    with pytest.raises(DecodeError):
        decode(Clock, "not bytes")  # type: ignore[arg-type]


def test_wrong_kind_is_a_decode_error() -> None:
    with pytest.raises(DecodeError):
        decode(Image, encode(SAMPLES[0]))  # a scan is not an image


def test_unknown_kind_is_a_programming_error() -> None:
    with pytest.raises(TypeError):
        decode(dict, b"\x00\x01\x00\x00")  # type: ignore[type-var]


def _ros_image(height: int, width: int, step: int, nbytes: int, encoding: str = "rgb8") -> bytes:
    t = TYPESTORE.types
    msg = t["sensor_msgs/msg/Image"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam"
        ),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=np.arange(nbytes, dtype=np.uint8),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def test_image_size_mismatch_is_a_clear_decode_error() -> None:
    with pytest.raises(DecodeError, match=r"height 4 \* step 12 = 48"):
        decode(Image, _ros_image(4, 4, 12, 47))
    with pytest.raises(DecodeError, match="step 6 < width 4"):
        decode(Image, _ros_image(4, 4, 6, 24))
    with pytest.raises(DecodeError, match="unsupported image encoding '16UC1'"):
        decode(Image, _ros_image(4, 4, 8, 32, encoding="16UC1"))


def test_image_row_padding_is_dropped() -> None:
    img = decode(Image, _ros_image(2, 3, 12, 24))  # 3 px * 3 ch = 9 bytes + 3 padding per row
    assert img.data.shape == (2, 3, 3)
    np.testing.assert_array_equal(img.data[1, 0], [12, 13, 14])


def _ros_joint_state(names: list[str], velocity: list[float]) -> bytes:
    t = TYPESTORE.types
    msg = t["sensor_msgs/msg/JointState"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=2, nanosec=5), frame_id=""
        ),
        name=names,
        position=np.zeros(0),
        velocity=np.array(velocity, dtype=np.float64),
        effort=np.zeros(0),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def test_wheel_command_joints_by_name() -> None:
    cmd = decode(WheelCommand, _ros_joint_state(["wheel_right_joint", "wheel_left_joint"], [2, 1]))
    assert (cmd.left, cmd.right) == (1.0, 2.0)
    with pytest.raises(DecodeError, match="lacks joint"):
        decode(WheelCommand, _ros_joint_state(["wheel_left_joint"], [1.0]))
    with pytest.raises(DecodeError, match="2 names but 1 velocities"):
        decode(WheelCommand, _ros_joint_state(list(WHEEL_JOINT_NAMES), [1.0]))


def test_multiarray_layout_mismatch() -> None:
    t = TYPESTORE.types
    dim = t["std_msgs/msg/MultiArrayDimension"](label="subgoal", size=9, stride=45)
    msg = t["std_msgs/msg/Float32MultiArray"](
        layout=t["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0),
        data=np.zeros(44, dtype=np.float32),
    )
    with pytest.raises(DecodeError, match="needs 9 values, has 44"):
        decode(PewValues, bytes(TYPESTORE.serialize_cdr(msg, "std_msgs/msg/Float32MultiArray")))


def test_big_endian_cdr_decodes() -> None:
    msg = SAMPLES[0]
    ros = TYPESTORE.deserialize_cdr(encode(msg), Scan.ROS_TYPE)
    big = bytes(TYPESTORE.serialize_cdr(ros, Scan.ROS_TYPE, little_endian=False))
    assert decode(Scan, big) == msg


# ----------------------------------------------------------------------------------------------
# Encoding errors, stamps, geometry
# ----------------------------------------------------------------------------------------------


def test_encode_rejects_bad_fields() -> None:
    with pytest.raises(EncodeError, match="uint8"):
        encode(Image(stamp=0.0, data=np.zeros((4, 4, 3), dtype=np.float32)))
    with pytest.raises(EncodeError, match=r"\(H, W, 3\)"):
        encode(Image(stamp=0.0, data=np.zeros((4, 4), dtype=np.uint8)))
    with pytest.raises(EncodeError, match="1-D"):
        encode(Scan.for_spec(0.0, np.zeros((2, 180), np.float32), SPEC))
    with pytest.raises(EncodeError, match="finite"):
        encode(Clock(stamp=math.nan))
    with pytest.raises(EncodeError, match="int32"):
        encode(Clock(stamp=2.0**40))


def test_mono_image_round_trip() -> None:
    img = Image(stamp=0.0, data=np.arange(12, dtype=np.uint8).reshape(3, 4, 1), encoding="mono8")
    assert decode(Image, encode(img)) == img


def test_sim_time_stamps_are_exact() -> None:
    for t in (0.0, 0.1, 12.3, 1234.5678, 99999.999999999, -0.25):
        _, nanosec = stamp_to_time(t)
        assert 0 <= nanosec < 1_000_000_000
        assert decode(Clock, encode(Clock(stamp=t))).stamp == t
    drifted = 0.1 + 0.2  # 0.30000000000000004: not on the nanosecond grid
    assert decode(Clock, encode(Clock(stamp=drifted))).stamp == wire_stamp(drifted) == 0.3


@given(sec=st.integers(0, 2**31 - 1), nanosec=st.integers(0, 999_999_999))
@example(sec=2**31 - 1, nanosec=999_999_881)  # the edge CI's hypothesis run once found
@example(sec=2**31 - 1, nanosec=999_999_880)
def test_wire_stamps_survive_float_seconds(sec: int, nanosec: int) -> None:
    # A scan stamp from a real robot goes wire -> float -> wire (in the WheelCommand answering
    # it): within float64 resolution of the epoch (~120 ns), and stable after that.
    t = time_to_stamp(sec, nanosec)
    if t == 2.0**31:  # the last ~119 ns of the range: no Time holds it (the test below)
        return
    sec2, nanosec2 = stamp_to_time(t)
    assert abs((sec2 - sec) * 1_000_000_000 + nanosec2 - nanosec) <= 200
    assert time_to_stamp(sec2, nanosec2) == t == wire_stamp(t)
    if sec < 4_000_000:  # below ~4e6 s a float resolves nanoseconds: exact
        assert (sec2, nanosec2) == (sec, nanosec)


def test_the_last_stamps_of_the_int32_range_cannot_be_carried() -> None:
    # sec = 2**31 - 1 with nanosec >= 999999881 rounds to the float 2**31, which no Time holds:
    # the runtime refuses such a stamp at input (tests/test_input_hardening.py, defect 1).
    assert time_to_stamp(2**31 - 1, 999_999_881) == 2.0**31
    with pytest.raises(EncodeError, match="does not fit"):
        stamp_to_time(2.0**31)
    assert stamp_to_time(-(2.0**31)) == (-(2**31), 0)


@given(t=st.floats(-1e9, 2e9))
def test_wire_stamp_is_idempotent(t: float) -> None:
    assert wire_stamp(wire_stamp(t)) == wire_stamp(t)
    assert abs(wire_stamp(t) - t) <= 0.5e-9 + math.ulp(t)


def test_yaw_is_wrapped_to_pi() -> None:
    odom = decode(Odometry, encode(Odometry(stamp=0.0, x=0.0, y=0.0, yaw=3.5)))
    assert odom.yaw == pytest.approx(3.5 - 2 * math.pi)


# ----------------------------------------------------------------------------------------------
# Validation against the spec
# ----------------------------------------------------------------------------------------------


def test_validate_scan() -> None:
    good = SAMPLES[0]
    assert validate_scan(good, SPEC) == []
    short = Scan.for_spec(0.0, np.ones(359, np.float32), SPEC)
    assert any("359 beams" in p for p in validate_scan(short, SPEC))
    rotated = Scan.for_spec(0.0, np.ones(360, np.float32), SPEC)
    rotated.angle_min = 0.0
    assert any("angle_min" in p for p in validate_scan(rotated, SPEC))
    coarse = Scan.for_spec(0.0, np.ones(360, np.float32), SPEC)
    coarse.angle_increment *= 1.01
    assert any("angle_increment" in p for p in validate_scan(coarse, SPEC))
    dead = Scan.for_spec(0.0, np.full(360, np.nan, np.float32), SPEC)
    assert any("every beam is NaN" in p for p in validate_scan(dead, SPEC))
    # nothing within range (REP 117: +inf is no return) is open space, not a dead sensor
    assert validate_scan(Scan.for_spec(0.0, np.full(360, np.inf, np.float32), SPEC), SPEC) == []
    negative = Scan.for_spec(0.0, -np.ones(360, np.float32), SPEC)
    assert any("negative" in p for p in validate_scan(negative, SPEC))
    # Wire round trip (float32 angles) must not trip the angle checks.
    assert validate_scan(decode(Scan, encode(good)), SPEC) == []


EDGE_RANGES = [0.0, -0.0, 1.0, -1.0, math.inf, -math.inf, math.nan, 5.0, -1e-30]


@given(st.lists(st.sampled_from(EDGE_RANGES), min_size=360, max_size=360))
@settings(max_examples=300, deadline=None)
def test_validate_scan_range_checks_match_their_definition(ranges: list[float]) -> None:
    """The one-pass fast path (min() finite and >= 0) says what the full checks say."""
    r = np.array(ranges, np.float32)
    finite = np.isfinite(r)
    expected = ["every beam is NaN"] * bool(np.isnan(r).all())
    expected += ["negative"] * bool(np.count_nonzero(r[finite] < 0))
    got = validate_scan(Scan.for_spec(0.0, r, SPEC), SPEC)
    assert len(got) == len(expected)
    assert all(word in p for word, p in zip(expected, got, strict=True))


def test_validate_image() -> None:
    assert validate_image(SAMPLES[1], SPEC) == []
    bgr = Image(stamp=0.0, data=np.zeros((128, 128, 3), np.uint8), encoding="bgr8")
    assert validate_image(decode(Image, encode(bgr)), SPEC) == [
        "image encoding 'bgr8', expected 'rgb8'"
    ]
    small = Image(stamp=0.0, data=np.zeros((64, 96, 3), np.uint8))
    assert validate_image(small, SPEC) == ["image is 96x64, spec expects 128x128"]


def test_validate_odometry() -> None:
    assert validate_odometry(SAMPLES[2]) == []
    assert validate_odometry(Odometry(stamp=0.0, x=math.nan, y=0.0, yaw=math.inf)) == [
        "odometry x, yaw not finite"
    ]


# ----------------------------------------------------------------------------------------------
# Key expressions
# ----------------------------------------------------------------------------------------------


def test_keys() -> None:
    k = keys()
    assert k.scan == "robot0/scan"
    assert k.image == "robot0/camera/image_raw"
    assert k.odom == "robot0/odom"
    assert k.goal == "robot0/goal_pose"
    assert k.cmd_wheels == "robot0/cmd_wheels"
    assert k.cmd_vel == "robot0/cmd_vel"
    assert k.subgoal == "robot0/pew/subgoal"
    assert k.pew_values == "robot0/pew/values"
    assert k.diagnostics == "robot0/diagnostics"
    assert k.clock == "robot0/clock"
    assert k.reset == "robot0/sim/reset"
    assert len(set(k.as_dict().values())) == len(k.as_dict())
    assert keys("fleet/r_2").scan == "fleet/r_2/scan"
    assert keys("").scan == "scan"  # a plain ROS 2 robot without namespace


@pytest.mark.parametrize("ns", ["/robot0", "robot0/", "robot*", "a/**/b", "a//b", "r$x", "0bot"])
def test_bad_namespace(ns: str) -> None:
    with pytest.raises(ValueError, match="namespace"):
        validate_namespace(ns)

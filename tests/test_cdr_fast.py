"""The hand-laid hot-path codecs (pew_runtime.wire.cdr_fast) against the rosbags reference.

The reference is ``encode``/``decode`` with the fast tables emptied: exactly the rosbags path
they ran before cdr_fast existed. Encoding must give the same bytes; decoding the same message,
field for field and bit for bit (floats compared as their bytes, arrays by dtype, bytes and
writability); on bad or odd input the same outcome (same message, or both raise).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from pew_runtime.wire import cdr_fast
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.ros import TYPESTORE
from pew_runtime.wire.stamps import yaw_to_quaternion
from pew_runtime.wire.types import (
    IMAGE_CHANNELS,
    DecodeError,
    EncodeError,
    Image,
    Odometry,
    Scan,
    WheelCommand,
)

T = TYPESTORE.types
RNG_SEED = 20240611
# Frame ids whose UTF-8 lengths cover 0..12 (every padding case, twice over for 8-alignment),
# plus multi-byte text and an embedded NUL (rosbags keeps it; so must we).
FRAME_IDS = [
    *("abcdefghijkl"[:n] for n in range(13)),
    "é",
    "odom_é€",
    "base\0scan",
    "laser_frame_with_a_long_name",
]


@contextmanager
def reference_only() -> Iterator[None]:
    """encode/decode as they were before cdr_fast: rosbags only."""
    saved = cdr_fast.DECODERS, cdr_fast.ENCODERS
    cdr_fast.DECODERS, cdr_fast.ENCODERS = {}, {}
    try:
        yield
    finally:
        cdr_fast.DECODERS, cdr_fast.ENCODERS = saved


def ref_encode(msg: Any) -> bytes:
    with reference_only():
        return encode(msg)


def ref_decode(kind: type, data: Any) -> Any:
    with reference_only():
        return decode(kind, data)


def outcome(fn: Callable[[], Any]) -> tuple[str, Any]:
    try:
        return "ok", fn()
    except Exception as exc:
        return "error", type(exc)


def bits(value: Any) -> Any:
    """A field in a form where == means identical: floats as their 8 bytes (NaN payloads, -0.0),
    arrays as (dtype, shape, bytes, writable)."""
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.str, value.shape, value.tobytes(), value.flags.writeable)
    if isinstance(value, float):
        return (type(value), struct.pack("<d", value))
    return (type(value), value)


def assert_same_message(got: Any, want: Any) -> None:
    assert type(got) is type(want)
    for name in vars(want):
        assert bits(getattr(got, name)) == bits(getattr(want, name)), name


def assert_same_outcome(kind: type, data: Any) -> None:
    """decode (fast first) and the reference agree; where the reference rejects, the fast
    function itself declines (None or an exception), not just decode's fallback."""
    got, want = outcome(lambda: decode(kind, data)), outcome(lambda: ref_decode(kind, data))
    assert got[0] == want[0], (len(data), got, want)
    if want[0] == "ok":
        assert_same_message(got[1], want[1])
    else:
        assert got[1] is want[1] is DecodeError
        fast = outcome(lambda: cdr_fast.DECODERS[kind](data))
        assert fast[0] == "error" or fast[1] is None, (len(data), fast)


def random_f32(rng: np.random.Generator, n: int) -> np.ndarray:
    """Any float32 bit pattern: NaNs with payloads, infinities, subnormals, -0.0."""
    return rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)


def random_f64(rng: np.random.Generator) -> float:
    kind = rng.integers(0, 4)
    if kind == 0:  # any bit pattern
        return struct.unpack("<d", rng.bytes(8))[0]
    if kind == 1:
        return float(rng.choice([0.0, -0.0, math.inf, -math.inf, math.nan, 5e-324, 1.7e308]))
    return float(rng.normal(0.0, 10.0 ** rng.integers(-3, 6)))


def ros_header(sec: int, nanosec: int, frame_id: str) -> Any:
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def random_stamp(rng: np.random.Generator) -> tuple[int, int]:
    """Any (sec, nanosec) a ROS driver could send, nanosec >= 1e9 included (rosbags takes it)."""
    sec = int(rng.choice([0, 1, -1, 2**31 - 1, -(2**31), int(rng.integers(-(2**31), 2**31))]))
    nanosec = int(rng.choice([0, 999_999_999, 2**32 - 1, int(rng.integers(0, 2**32))]))
    return sec, nanosec


def ros_bytes(msg: Any, ros_type: str, little_endian: bool = True) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, ros_type, little_endian=little_endian))


def scan_bytes(
    rng: np.random.Generator, beams: int, n_intensities: int, frame_id: str = "base_scan"
) -> bytes:
    f32 = [float(v) for v in random_f32(rng, 7)]  # angle_max too, which decode ignores
    ros = T[Scan.ROS_TYPE](
        header=ros_header(*random_stamp(rng), frame_id),
        angle_min=f32[0],
        angle_max=f32[1],
        angle_increment=f32[2],
        time_increment=f32[3],
        scan_time=f32[4],
        range_min=f32[5],
        range_max=f32[6],
        ranges=random_f32(rng, beams),
        intensities=random_f32(rng, n_intensities),
    )
    return ros_bytes(ros, Scan.ROS_TYPE)


def odometry_bytes(
    rng: np.random.Generator, frame_id: str = "odom", child: str = "base_link"
) -> bytes:
    """Every field random, the ones Odometry drops (z, roll/pitch rates, covariances) too, so a
    decoder reading the wrong slot cannot pass."""
    f = [random_f64(rng) for _ in range(13)]
    if rng.random() < 0.5:  # a proper heading quaternion, yaw anywhere in [-pi, pi]
        f[3:7] = yaw_to_quaternion(float(rng.uniform(-math.pi, math.pi)))
    vec3, point = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Point"]
    ros = T[Odometry.ROS_TYPE](
        header=ros_header(*random_stamp(rng), frame_id),
        child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=point(x=f[0], y=f[1], z=f[2]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=f[3], y=f[4], z=f[5], w=f[6]),
            ),
            covariance=rng.normal(size=36),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=vec3(x=f[7], y=f[8], z=f[9]), angular=vec3(x=f[10], y=f[11], z=f[12])
            ),
            covariance=rng.normal(size=36),
        ),
    )
    return ros_bytes(ros, Odometry.ROS_TYPE)


def image_bytes(
    rng: np.random.Generator,
    height: int,
    width: int,
    encoding: str = "rgb8",
    pad: int = 0,
    frame_id: str = "camera",
    channels: int | None = None,
) -> bytes:
    """A sensor_msgs/Image with random pixels and ``pad`` bytes of row padding (step >
    width * channels); ``channels`` overrides the encoding's for an inconsistent message."""
    c = IMAGE_CHANNELS.get(encoding, 2) if channels is None else channels
    step = width * c + pad
    ros = T[Image.ROS_TYPE](
        header=ros_header(*random_stamp(rng), frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=int(rng.integers(0, 2)),  # ignored by both decoders
        step=step,
        data=rng.integers(0, 256, height * step, dtype=np.uint8),
    )
    return ros_bytes(ros, Image.ROS_TYPE)


# ----------------------------------------------------------------------------------------------
# Encode: WheelCommand -> JointState, byte for byte
# ----------------------------------------------------------------------------------------------

STAMPS = [
    0.0,
    -0.0,
    1e-10,
    -1e-10,  # floor is -1, nanosec rounds up to 1e9: carried into sec 0
    0.30000000000000004,
    12.25,
    0.9999999999,  # rounds to the next second
    1.0000000004,
    1.0000000005,
    2.5e-9,
    -2.5,
    1.7e9 + 0.123456789,
    2.0**31 - 1,
    2.0**31 - 1e-7,
    -(2.0**31),
    7,  # an int stamp: stamp_to_time takes it, on either path
]
SPEEDS = [0.0, -0.0, 1.0, -7.5, 1e308, -1e308, 5e-324, math.inf, -math.inf, math.nan, -math.nan]


def wheel_commands() -> list[WheelCommand]:
    rng = np.random.default_rng(RNG_SEED)
    nan_payload = struct.unpack("<d", b"\x01\x00\x00\x00\x00\x00\xf8\x7f")[0]
    out = [
        WheelCommand(stamp=s, left=left, right=right, frame_id=f)
        for s in STAMPS
        for left, right in [(0.0, 0.0), (7.5, -3.25), (nan_payload, -0.0)]
        for f in ("", "base_link")
    ]
    out += [WheelCommand(stamp=0.5, left=left, right=right) for left in SPEEDS for right in SPEEDS]
    out += [WheelCommand(stamp=1.0, left=1.0, right=2.0, frame_id=f) for f in FRAME_IDS]
    for _ in range(300):
        sec = int(rng.integers(-(2**31), 2**31))
        stamp = sec + float(rng.random()) if rng.random() < 0.7 else float(rng.uniform(0, 1e4))
        out.append(
            WheelCommand(
                stamp=stamp,
                left=random_f64(rng),
                right=random_f64(rng),
                frame_id=FRAME_IDS[int(rng.integers(0, len(FRAME_IDS)))],
            )
        )
    return out


def test_encode_wheel_command_bytes_match_rosbags() -> None:
    for msg in wheel_commands():
        want = outcome(lambda msg=msg: ref_encode(msg))
        if want[0] == "error":  # stamps out of int32 range after rounding
            assert outcome(lambda msg=msg: encode(msg)) == want
            continue
        fast = cdr_fast.encode_wheel_command(msg)
        assert fast is not None
        assert type(fast) is bytes
        assert fast == want[1], msg
        assert encode(msg) == want[1]


def test_encode_odd_fields_go_to_the_reference() -> None:
    """Non-float speeds, non-str frame ids and bad stamps: the fast path declines, and encode
    converts or raises exactly as the reference does."""
    odd: list[Any] = [
        WheelCommand(stamp=1.0, left=1, right=2.0),
        WheelCommand(stamp=1.0, left=1.0, right=True),
        WheelCommand(stamp=1.0, left=np.float64(1.5), right=np.float32(0.1)),
        WheelCommand(stamp=1.0, left=1.0, right=2**2000),
        WheelCommand(stamp=1.0, left=None, right=2.0),  # type: ignore[arg-type]
        WheelCommand(stamp=1.0, left="1.5", right=2.0),  # type: ignore[arg-type]
        WheelCommand(stamp=1.0, left=1.0, right=2.0, frame_id=b"odom"),  # type: ignore[arg-type]
        WheelCommand(stamp=1.0, left=1.0, right=2.0, frame_id=None),  # type: ignore[arg-type]
    ]
    for msg in odd:
        assert cdr_fast.encode_wheel_command(msg) is None
    odd += [
        WheelCommand(stamp=1.0, left=1.0, right=2.0, frame_id="\ud800"),  # not UTF-8 encodable
        WheelCommand(stamp=math.nan, left=1.0, right=2.0),
        WheelCommand(stamp=math.inf, left=1.0, right=2.0),
        WheelCommand(stamp=2.0**31, left=1.0, right=2.0),
        WheelCommand(stamp=-(2.0**31) - 1, left=1.0, right=2.0),
        WheelCommand(stamp="1.0", left=1.0, right=2.0),  # type: ignore[arg-type]
        WheelCommand(stamp=None, left=1.0, right=2.0),  # type: ignore[arg-type]
    ]
    for msg in odd:
        got, want = outcome(lambda msg=msg: encode(msg)), outcome(lambda msg=msg: ref_encode(msg))
        assert got == want, msg
        assert got[1] is EncodeError or type(got[1]) is bytes


# ----------------------------------------------------------------------------------------------
# Decode: the same message, field for field
# ----------------------------------------------------------------------------------------------


def test_decode_scan_matches_rosbags() -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    for beams in (0, 1, 2, 3, 360, 361):
        for n_int in {0, 1, beams}:
            for frame_id in FRAME_IDS:
                data = scan_bytes(rng, beams, n_int, frame_id)
                want = ref_decode(Scan, data)
                fast = cdr_fast.decode_scan(data)
                assert fast is not None, (beams, n_int, frame_id)
                assert_same_message(fast, want)
                assert_same_message(decode(Scan, data), want)


def test_decode_odometry_matches_rosbags() -> None:
    rng = np.random.default_rng(RNG_SEED + 2)
    for frame_id in FRAME_IDS:
        for child in FRAME_IDS:
            data = odometry_bytes(rng, frame_id, child)
            want = ref_decode(Odometry, data)
            fast = cdr_fast.decode_odometry(data)
            assert fast is not None, (frame_id, child)
            assert_same_message(fast, want)
    for _ in range(300):
        data = odometry_bytes(rng)
        assert_same_message(decode(Odometry, data), ref_decode(Odometry, data))


def test_decode_image_matches_rosbags() -> None:
    rng = np.random.default_rng(RNG_SEED + 12)
    for encoding in (*IMAGE_CHANNELS, "16UC1", "", "rgb8 "):  # the last three: refused by both
        for height, width in ((0, 0), (0, 3), (1, 1), (3, 5), (128, 128)):
            for pad in (0, 1, 3):
                data = image_bytes(rng, height, width, encoding, pad)
                assert_same_outcome(Image, data)
                if encoding in IMAGE_CHANNELS:
                    fast = cdr_fast.decode_image(data)
                    assert fast is not None, (encoding, height, width, pad)
                    assert_same_message(fast, ref_decode(Image, data))
    for frame_id in FRAME_IDS:
        data = image_bytes(rng, 2, 3, "bgr8", 1, frame_id)
        assert_same_message(cdr_fast.decode_image(data), ref_decode(Image, data))
    # step too short for the width, data count not height * step: both refuse.
    for channels in (1, 2):
        assert_same_outcome(Image, image_bytes(rng, 2, 3, "rgb8", channels=channels))
    sent = Image(1.5, rng.integers(0, 256, (128, 128, 3), dtype=np.uint8))
    assert decode(Image, encode(sent)) == sent  # what the bridge sends, through the public API


def test_decode_round_trips_runtime_messages() -> None:
    """What the sim bridge actually sends, through the public API."""
    rng = np.random.default_rng(RNG_SEED + 3)
    for i in range(50):
        scan = Scan(
            stamp=i * 0.1,
            ranges=rng.uniform(0.05, 5.6, 360).astype(np.float32),
            angle_min=float(np.float32(-math.pi)),
            angle_increment=float(np.float32(2 * math.pi / 360)),
            range_min=float(np.float32(0.12)),
            range_max=float(np.float32(5.6)),
            scan_time=float(np.float32(0.1)),
        )
        data = encode(scan)
        assert_same_message(decode(Scan, data), ref_decode(Scan, data))
        odom = Odometry(
            stamp=i * 0.02,
            x=float(rng.normal()),
            y=float(rng.normal()),
            yaw=float(rng.uniform(-math.pi, math.pi)),
            vx=float(rng.normal()),
            wz=float(rng.normal()),
        )
        data = encode(odom)
        got = decode(Odometry, data)
        assert_same_message(got, ref_decode(Odometry, data))
        assert got.yaw == pytest.approx(odom.yaw, abs=1e-12)


def test_decoded_arrays_are_views_like_the_reference() -> None:
    rng = np.random.default_rng(RNG_SEED + 4)
    data = scan_bytes(rng, 360, 360)
    from_bytes = decode(Scan, data)
    assert not from_bytes.ranges.flags.writeable  # a view into immutable bytes
    buf = bytearray(data)
    got, want = decode(Scan, buf), ref_decode(Scan, buf)
    assert_same_message(got, want)
    assert got.ranges.flags.writeable and np.shares_memory(got.ranges, want.ranges)
    buf[-4:] = struct.pack("<f", 42.0)  # the last intensity: the view sees the payload
    assert got.intensities[-1] == 42.0
    view = memoryview(data)  # not taken by the fast path; the reference decodes it as before
    assert_same_message(decode(Scan, view), ref_decode(Scan, view))


def test_big_endian_and_encapsulation_options() -> None:
    rng = np.random.default_rng(RNG_SEED + 5)
    samples = [
        (Scan, scan_bytes(rng, 5, 5)),
        (Odometry, odometry_bytes(rng)),
        (Image, image_bytes(rng, 2, 3, "rgb8", 1)),
    ]
    for kind, data in samples:
        ros = TYPESTORE.deserialize_cdr(data, kind.ROS_TYPE)
        big = ros_bytes(ros, kind.ROS_TYPE, little_endian=False)
        assert cdr_fast.DECODERS[kind](big) is None  # big endian: the reference's job
        assert_same_message(decode(kind, big), ref_decode(kind, big))
        assert decode(kind, big) == decode(kind, data)
        for options in (b"\x00\x00", b"\x00\x03", b"\xff\xff"):  # rosbags ignores them
            assert_same_outcome(kind, data[:2] + options + data[4:])
        for enc in (b"\x00\x02", b"\x01\x01", b"\x00\x03", b"\x01\x00"):
            assert_same_outcome(kind, enc + data[2:])


# ----------------------------------------------------------------------------------------------
# Bad bytes: the same outcome as the reference, always
# ----------------------------------------------------------------------------------------------


def bad_byte_samples() -> list[tuple[type, bytes]]:
    rng = np.random.default_rng(RNG_SEED + 6)
    return [
        (Scan, scan_bytes(rng, 0, 0, "")),
        (Scan, scan_bytes(rng, 1, 0, "ab")),
        (Scan, scan_bytes(rng, 3, 3, "abc")),
        (Scan, scan_bytes(rng, 2, 1, "laser")),
        (Scan, scan_bytes(rng, 361, 0, "base_scan")),
        (Odometry, odometry_bytes(rng, "", "")),
        (Odometry, odometry_bytes(rng, "odom", "base_link")),
        (Odometry, odometry_bytes(rng, "abc", "abcdefg")),
        (Image, image_bytes(rng, 2, 3, "rgb8", 1, "cam")),
        (Image, image_bytes(rng, 1, 2, "mono8", 0, "")),
        (Image, image_bytes(rng, 2, 2, "bgra8", 3, "camera_optical")),
    ]


@pytest.mark.parametrize(("kind", "data"), bad_byte_samples())
def test_truncations_and_trailing_bytes(kind: type, data: bytes) -> None:
    # Every truncation is rejected by both (rosbags tolerates only up to 3 trailing bytes, and
    # none of these messages can lose bytes without losing a field).
    for n in range(len(data)):
        assert_same_outcome(kind, data[:n])
        assert_same_outcome(kind, bytearray(data[:n]))
    for extra in range(9):  # up to 3 extra bytes decode, more do not
        assert_same_outcome(kind, data + b"\xa5" * extra)
        if extra <= 3:  # and the fast path takes them itself
            assert cdr_fast.DECODERS[kind](data + b"\xa5" * extra) is not None


def test_zero_length_strings_are_rejected() -> None:
    # A string length of 0 (no room for the NUL) is invalid CDR, which rosbags rejects. Built so
    # that everything after it would parse if a decoder skipped that check: the frame_id's
    # 4 bytes (NUL and padding) cut out, the rest moved up to where a 0-length string ends.
    rng = np.random.default_rng(RNG_SEED + 11)
    for kind, data in [(Scan, scan_bytes(rng, 3, 1, "")), (Odometry, odometry_bytes(rng, "", "x"))]:
        assert data[12:20] == b"\x01\0\0\0\0\0\0\0"  # length 1, NUL, 3 bytes of padding
        crafted = data[:12] + b"\0\0\0\0" + data[20:]
        assert_same_outcome(kind, crafted)
        with pytest.raises(DecodeError):
            decode(kind, crafted)
    # child_frame_id "" -> length 0: the pose then starts at the next 8-aligned offset
    data = odometry_bytes(rng, "abcdefgh", "")  # frame_id ends at 25, child length at 28
    assert data[28:36] == b"\x01\0\0\0\0\0\0\0"
    crafted = data[:28] + b"\0\0\0\0" + data[36:]  # pose moves from 36 to 32: misaligned
    assert_same_outcome(Odometry, crafted)
    crafted = data[:28] + b"\0\0\0\0\0\0\0\0" + data[36:]  # still 8 past 28: aligned
    assert_same_outcome(Odometry, crafted)
    with pytest.raises(DecodeError):
        decode(Odometry, crafted)


@pytest.mark.parametrize(("kind", "data"), bad_byte_samples())
def test_every_byte_corrupted(kind: type, data: bytes) -> None:
    # Each byte of the header, strings and counts set to values that hit the edges: a string
    # length or count of 0, off by one, or huge; a NUL terminator made non-NUL; bad UTF-8.
    limit = min(len(data), 120)
    for pos in range(limit):
        for value in {0x00, 0x01, 0x80, 0xFF, data[pos] ^ 0x01, (data[pos] + 4) & 0xFF}:
            corrupt = bytearray(data)
            corrupt[pos] = value
            assert_same_outcome(kind, bytes(corrupt))


@pytest.mark.parametrize(("kind", "data"), bad_byte_samples())
def test_random_corruption(kind: type, data: bytes) -> None:
    rng = np.random.default_rng(RNG_SEED + 7)
    for _ in range(300):
        corrupt = bytearray(data)
        for pos in rng.integers(0, len(data), int(rng.integers(1, 5))):
            corrupt[pos] = int(rng.integers(0, 256))
        assert_same_outcome(kind, bytes(corrupt))


def test_length_fields_at_their_edges() -> None:
    # Rewrite each string length and sequence count of a valid message to values around the
    # truth; only the true value (and, for a string, nothing else) may decode.
    rng = np.random.default_rng(RNG_SEED + 8)
    scan = scan_bytes(rng, 4, 2, "las")  # frame_id length at 12; counts after it
    n = struct.unpack_from("<I", scan, 12)[0]
    ranges_at = ((16 + n + 3) & -4) + 28
    fields = [(Scan, scan, 12), (Scan, scan, ranges_at), (Scan, scan, ranges_at + 4 + 4 * 4)]
    odom = odometry_bytes(rng, "odom", "base_link")
    fields += [(Odometry, odom, 12), (Odometry, odom, 24)]  # frame_id and child_frame_id
    for kind, data, at in fields:
        true = struct.unpack_from("<I", data, at)[0]
        for value in {0, 1, 2**31, 2**32 - 1, *(max(true + d, 0) for d in range(-5, 9))}:
            edited = bytearray(data)
            struct.pack_into("<I", edited, at, value)
            assert_same_outcome(kind, bytes(edited))


def test_non_utf8_and_unterminated_strings() -> None:
    rng = np.random.default_rng(RNG_SEED + 9)
    for kind, data in [(Scan, scan_bytes(rng, 3, 0, "abcd")), (Odometry, odometry_bytes(rng))]:
        for patch in (b"\xff", b"\xc3", b"\xed\xa0\x80"[:2], b"\x00"):
            edited = bytearray(data)
            edited[16 : 16 + len(patch)] = patch
            assert_same_outcome(kind, bytes(edited))
        edited = bytearray(data)
        n = struct.unpack_from("<I", data, 12)[0]
        edited[16 + n - 1] = ord("x")  # terminator gone
        assert_same_outcome(kind, bytes(edited))
        assert decode(kind, data) is not None


def test_not_bytes_is_a_decode_error() -> None:
    for junk in (None, "not bytes", 3, [0, 1, 0, 0]):
        for kind in (Scan, Odometry):
            with pytest.raises(DecodeError):
                decode(kind, junk)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# The fast path is the one taken
# ----------------------------------------------------------------------------------------------


def test_fast_path_is_used(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(RNG_SEED + 10)
    scan, odom = scan_bytes(rng, 360, 0), odometry_bytes(rng)
    cmd = WheelCommand(stamp=3.25, left=1.5, right=-2.0)
    want = ref_decode(Scan, scan), ref_decode(Odometry, odom), ref_encode(cmd)

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("reference path taken")

    monkeypatch.setattr(TYPESTORE, "deserialize_cdr", broken)
    monkeypatch.setattr(TYPESTORE, "serialize_cdr", broken)
    assert_same_message(decode(Scan, scan), want[0])
    assert_same_message(decode(Odometry, odom), want[1])
    assert encode(cmd) == want[2]
    # ... and what the fast path declines really goes to the (here broken) reference.
    with pytest.raises(DecodeError, match="reference path taken"):
        decode(Scan, scan + b"\0" * 4)
    with pytest.raises(EncodeError, match="reference path taken"):
        encode(WheelCommand(stamp=3.25, left=1, right=-2.0))

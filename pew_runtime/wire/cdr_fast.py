"""Hand-laid CDR for the messages on the runtime's hot path; rosbags stays the reference.

Why this exists: the runtime decodes a 360-beam ``sensor_msgs/msg/LaserScan`` (10 Hz) and a
``nav_msgs/msg/Odometry`` (50 Hz) in zenoh callbacks and encodes one ``sensor_msgs/msg/JointState``
wheel command per scan. Through rosbags' generic ``deserialize_cdr``/``serialize_cdr`` plus the
dataclass conversion in :mod:`pew_runtime.wire`, with caches cold after an idle control period,
decoding a scan and encoding a wheel command take most of the runtime's budget for scan ->
command (its target: under 300 us p50; ``benchmarks/bench_cold_tick.py``, docs/results.md,
"The cold LL tick"). The generic path runs many small generated functions and builds rosbags
objects only to copy their fields out again; each function below is a few ``struct`` calls and
one ``np.frombuffer``, so little code has to be fetched back into a cold cache.
``sensor_msgs/msg/Image`` (5 Hz, 49 KB) is here too because a camera frame can reach zenoh's
callback thread just before a scan, which then waits for the frame's callback, and the fast
decode shortens that wait (the ``frame`` rows of ``benchmarks/bench_cold_tick.py``). Scans right
behind a frame still arrive later than the others (the transfer and the callback itself;
docs/results.md, "Camera frames ahead of scans").

Contract (what :func:`pew_runtime.wire.encode` / ``decode`` rely on):

* rosbags is the reference and the fallback. A fast function returns the message (or bytes) or
  ``None``/raises; on either, ``encode``/``decode`` run the rosbags path, which decides errors
  (``EncodeError``/``DecodeError``) exactly as it does for every other type. So a fast function
  only needs to be right on the input it accepts, and must never accept what the reference
  rejects.
* Decoders accept little-endian CDR only (encapsulation ``00 01``; the two option bytes are
  ignored, as rosbags does) and up to 3 trailing bytes (rosbags' tolerance for alignment
  padding; more is a size mismatch). Strings must have a length >= 1, fit the buffer and end in
  NUL; the bytes before the NUL are strict UTF-8 (embedded NULs kept, as rosbags keeps them).
  Padding bytes are not checked, as rosbags does not check them.
* Arrays are ``np.frombuffer`` views into the payload, as rosbags returns them: read-only for
  ``bytes``, writable and shared for ``bytearray``.
* Float fields go through the same ``struct`` conversions as rosbags (bit-identical, NaN
  payloads included); stamps through :func:`~pew_runtime.wire.time_to_stamp` and
  :func:`~pew_runtime.wire.stamp_to_time`, yaw through
  :func:`~pew_runtime.wire.quaternion_to_yaw`.
* The encoder handles only ``float`` wheel speeds and a ``str`` frame id; anything else (ints,
  numpy scalars, a bad stamp) goes to the reference, which converts or raises.

``tests/test_cdr_fast.py`` pins all of it against rosbags: byte equality of every encoded
command, field-for-field equality of decoded messages, and identical outcomes (same message, or
both rejected) on every truncation and on random byte flips.

Offsets below are absolute (from the start of the payload); CDR aligns relative to the byte
after the 4-byte encapsulation header, so "8-aligned" means ``offset % 8 == 4``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from struct import Struct
from typing import Any

import numpy as np

# The types and stamp arithmetic only, never the codec (which imports this module): one way.
from pew_runtime.wire.stamps import quaternion_to_yaw, stamp_to_time, time_to_stamp
from pew_runtime.wire.types import (
    IMAGE_CHANNELS,
    WHEEL_JOINT_NAMES,
    Image,
    Odometry,
    Scan,
    WheelCommand,
)

# Encapsulation (uint16 LE 256 is the bytes 00 01: CDR little endian, then 2 option bytes),
# then std_msgs/Header's stamp (int32 sec, uint32 nanosec) and its frame_id's length (uint32).
# Every message here starts this way; the frame_id's bytes follow at offset 16.
_HEAD = Struct("<H2xiII")
_CDR_LE = 256
_HEAD_UNPACK = _HEAD.unpack_from
_HEAD_PACK = _HEAD.pack
_U32_UNPACK = Struct("<I").unpack_from
# LaserScan after the header (4-aligned): angle_min, angle_max, angle_increment, time_increment,
# scan_time, range_min, range_max (float32), then the ranges count (uint32).
_SCAN_BODY_UNPACK = Struct("<7fI").unpack_from
# Odometry after child_frame_id (8-aligned): pose.position x, y (z skipped), orientation x, y, z,
# w, 36 covariance doubles (skipped, but they must be there), twist.linear x, y (z skipped),
# angular x, y (skipped), z, 36 covariance doubles (skipped). 680 bytes; nothing follows.
_ODOM_BODY = Struct("<2d8x4d288x2d24xd288x")
_ODOM_BODY_UNPACK = _ODOM_BODY.unpack_from
_ODOM_BODY_SIZE = _ODOM_BODY.size
# Image after the header (4-aligned): height, width, then the encoding string's length; after the
# encoding's text, is_bigendian (uint8, ignored as the reference ignores it), then 4-aligned step
# and the data count.
_3U32_UNPACK = Struct("<3I").unpack_from
_2U32_UNPACK = Struct("<2I").unpack_from
_U8 = np.dtype(np.uint8)
# JointState's velocity values and the (empty) effort count that ends the message.
_JS_TAIL_PACK = Struct("<2d4x").pack
_F32 = np.dtype(np.float32)
_frombuffer = np.frombuffer
_MAX_TRAILING = 3  # rosbags accepts up to 3 bytes after the message (alignment padding)


def _joint_state_middle(frame_len: int) -> bytes:
    """JointState bytes between the frame_id's text and the velocity values.

    frame_id's NUL and padding, ``name`` (the two wheel joints), an empty ``position``, the
    ``velocity`` count (2) and the padding that 8-aligns its doubles. Only the padding depends
    on the frame_id's length, and only through ``frame_len % 8``.
    """
    out = bytearray(b"\0")  # frame_id's terminator
    pos = 16 + frame_len + 1

    def align(size: int) -> None:
        nonlocal pos
        pad = -(pos - 4) % size
        out.extend(bytes(pad))
        pos += pad

    def put(data: bytes) -> None:
        nonlocal pos
        out.extend(data)
        pos += len(data)

    u32 = Struct("<I").pack
    align(4)
    put(u32(len(WHEEL_JOINT_NAMES)))  # name: sequence<string>
    for name in WHEEL_JOINT_NAMES:
        align(4)
        raw = name.encode()
        put(u32(len(raw) + 1) + raw + b"\0")
    align(4)
    put(u32(0))  # position: empty sequence<float64>, so no padding after its count
    put(u32(2))  # velocity: two float64 ...
    align(8)  # ... 8-aligned
    return bytes(out)


_JS_MIDDLE: tuple[bytes, ...] = tuple(_joint_state_middle(n) for n in range(8))
# On a big-endian host rosbags byte-swaps decoded arrays into native order and these decoders
# would not: there they are simply not offered.
_LITTLE_ENDIAN_HOST = sys.byteorder == "little"


def decode_scan(data: bytes | bytearray) -> Scan | None:
    """LaserScan CDR -> :class:`Scan`, or ``None``/an exception for the reference to decide."""
    enc, sec, nanosec, n = _HEAD_UNPACK(data)
    end = 16 + n  # frame_id ends here, its NUL at end - 1 (IndexError if past the data)
    if enc != _CDR_LE or not n or data[end - 1]:
        return None
    frame_id = str(data[16 : end - 1], "utf-8")
    pos = (end + 3) & -4
    angle_min, _angle_max, angle_inc, time_inc, scan_time, range_min, range_max, count = (
        _SCAN_BODY_UNPACK(data, pos)
    )
    pos += 32
    ranges = _frombuffer(data, _F32, count, pos)  # ValueError if the data is short
    pos += 4 * count
    (count,) = _U32_UNPACK(data, pos)
    pos += 4
    intensities = _frombuffer(data, _F32, count, pos)
    if len(data) - pos - 4 * count > _MAX_TRAILING:
        return None
    # Positional, in Scan's field order; the tests compare against the keyword-built reference.
    return Scan(
        time_to_stamp(sec, nanosec),
        ranges,
        angle_min,
        angle_inc,
        range_min,
        range_max,
        frame_id,
        scan_time,
        time_inc,
        intensities,
    )


def decode_odometry(data: bytes | bytearray) -> Odometry | None:
    """Odometry CDR -> :class:`Odometry`, or ``None``/an exception for the reference to decide."""
    enc, sec, nanosec, n = _HEAD_UNPACK(data)
    end = 16 + n
    if enc != _CDR_LE or not n or data[end - 1]:
        return None
    pos = (end + 3) & -4
    (m,) = _U32_UNPACK(data, pos)  # child_frame_id
    start = pos + 4
    child_end = start + m
    if not m or data[child_end - 1]:
        return None
    pos = ((child_end + 3) & -8) + 4  # 8-aligned after the header: offset % 8 == 4
    x, y, qx, qy, qz, qw, vx, vy, wz = _ODOM_BODY_UNPACK(data, pos)
    if len(data) - pos - _ODOM_BODY_SIZE > _MAX_TRAILING:
        return None
    return Odometry(
        time_to_stamp(sec, nanosec),
        x,
        y,
        quaternion_to_yaw(qx, qy, qz, qw),
        vx,
        vy,
        wz,
        str(data[16 : end - 1], "utf-8"),
        str(data[start : child_end - 1], "utf-8"),
    )


def decode_image(data: bytes | bytearray) -> Image | None:
    """Image CDR -> :class:`Image`, or ``None``/an exception for the reference to decide."""
    enc, sec, nanosec, n = _HEAD_UNPACK(data)
    end = 16 + n
    if enc != _CDR_LE or not n or data[end - 1]:
        return None
    pos = (end + 3) & -4
    height, width, m = _3U32_UNPACK(data, pos)
    start = pos + 12
    enc_end = start + m
    if not m or data[enc_end - 1]:
        return None
    encoding = str(data[start : enc_end - 1], "utf-8")
    channels = IMAGE_CHANNELS.get(encoding)
    if channels is None:
        return None  # the reference says which encodings it takes
    pos = (enc_end + 1 + 3) & -4  # past is_bigendian
    step, count = _2U32_UNPACK(data, pos)
    pos += 8
    if step < width * channels or count != height * step:
        return None
    raw = _frombuffer(data, _U8, count, pos)  # ValueError if the data is short
    if len(data) - pos - count > _MAX_TRAILING:
        return None
    # As the reference lays it out: rows of ``step`` bytes, padding sliced off, no copy.
    rows = raw.reshape(height, step)[:, : width * channels]
    return Image(
        time_to_stamp(sec, nanosec),
        rows.reshape(height, width, channels),
        encoding,
        str(data[16 : end - 1], "utf-8"),
    )


def encode_wheel_command(msg: WheelCommand) -> bytes | None:
    """:class:`WheelCommand` -> JointState CDR, or ``None``/an exception for the reference."""
    frame_id, left, right = msg.frame_id, msg.left, msg.right
    if type(left) is not float or type(right) is not float or type(frame_id) is not str:
        return None
    raw = frame_id.encode()
    n = len(raw)
    sec, nanosec = stamp_to_time(msg.stamp)
    return b"".join(
        (
            _HEAD_PACK(_CDR_LE, sec, nanosec, n + 1),
            raw,
            _JS_MIDDLE[n & 7],
            _JS_TAIL_PACK(left, right),
        )
    )


# What messages.encode/decode try first, by message class. The encoder packs explicitly little
# endian, so it is right on any host.
DECODERS: dict[type, Callable[[Any], Any]] = (
    {Scan: decode_scan, Odometry: decode_odometry, Image: decode_image}
    if _LITTLE_ENDIAN_HOST
    else {}
)
ENCODERS: dict[type, Callable[[Any], Any]] = {WheelCommand: encode_wheel_command}

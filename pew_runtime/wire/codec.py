"""The codec: ``encode(msg) -> bytes`` and ``decode(Kind, data) -> Kind`` (ROS 2 CDR).

Hot types first take the hand-laid path (:mod:`pew_runtime.wire.cdr_fast`, byte-identical); the
rest, and whatever it declines, go through the rosbags reference (:mod:`.ros`), which decides
every error. ``decode`` raises :class:`DecodeError` and nothing else, whatever bytes it gets.
"""

from __future__ import annotations

from pew_runtime.wire import cdr_fast
from pew_runtime.wire.ros import TYPESTORE, codec_of
from pew_runtime.wire.types import DecodeError, EncodeError, M, Message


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
    ros_codec = codec_of(type(msg))
    ros_type = type(msg).ROS_TYPE
    try:
        return bytes(TYPESTORE.serialize_cdr(ros_codec.to_ros(msg), ros_type, little_endian=True))
    except EncodeError:
        raise
    except Exception as exc:  # struct.error on out-of-range ints, TypeError on wrong field types
        raise EncodeError(f"cannot encode {type(msg).__name__} as {ros_type}: {exc}") from exc


def decode(kind: type[M], data: bytes | bytearray | memoryview) -> M:
    """CDR bytes -> ``kind`` instance. Raises :class:`DecodeError`, and only that, on bad bytes."""
    # Hot types first take a hand-laid path (cdr_fast) that gives the same message; bytes it
    # does not take (None or an exception: big endian, bad or odd input) go through rosbags,
    # which decides DecodeError exactly as it does for the other types.
    fast = cdr_fast.DECODERS.get(kind)
    if fast is not None and (type(data) is bytes or type(data) is bytearray):
        try:
            msg = fast(data)
        except Exception:
            msg = None
        if msg is not None:
            return msg
    ros_codec = codec_of(kind)
    try:
        view = memoryview(data)  # slicing a memoryview copies nothing (an image is 49 KB)
        ros = TYPESTORE.deserialize_cdr(view, kind.ROS_TYPE)
        return ros_codec.from_ros(ros)
    except DecodeError:
        raise
    except Exception as exc:  # the contract is DecodeError for *any* bad input
        size = len(data) if hasattr(data, "__len__") else "?"
        raise DecodeError(
            f"cannot decode {kind.__name__} ({kind.ROS_TYPE}) from {size} bytes: {exc}"
        ) from exc

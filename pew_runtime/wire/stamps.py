"""Stamps and headings as the wire carries them: float seconds <-> builtin_interfaces/Time,
yaw <-> quaternion. Pure arithmetic, shared by the rosbags conversion and the hand-laid codecs
(:mod:`pew_runtime.wire.cdr_fast`), so both give the same numbers."""

from __future__ import annotations

import math

from pew_runtime.wire.types import EncodeError

_INT32_MAX = 2**31 - 1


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

"""Validation against the spec: the problems the runtime counts and reports for a message it
decoded (an empty list: valid), never an exception (docs/reliability.md, "Input bounds")."""

from __future__ import annotations

import math

import numpy as np

from pew_runtime.contract.spec import Spec
from pew_runtime.wire.stamps import stamp_to_time
from pew_runtime.wire.types import EncodeError, GoalPose, Image, Odometry, Scan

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


MAX_TEXT = 256  # characters of any wire string copied into a reason, diagnostics or a log
MAX_FRAME_ID = 256  # characters of a frame name: tf2 frames are short words ("base_link")


def clip(text: str, limit: int = MAX_TEXT) -> str:
    """``text`` cut to ``limit`` characters, saying how long it was: a reason that quotes wire
    data (a 4 MB ``frame_id``) stays small wherever it is copied."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


def name(text: str, limit: int = 64) -> str:
    """A wire name (a frame, an encoding) quoted for a reason: ``repr`` of at most ``limit``
    characters of it, cut before quoting so a huge one costs nothing to format."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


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
    them to range_max), and a scan of nothing but +inf is open space (nothing within range);
    a scan whose every beam is NaN measured nothing at all (a dead or blocked sensor). Every float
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
    if n and np.isnan(ranges).all():
        problems.append("scan has no valid range: every beam is NaN (sensor dead or blocked)")
    finite = np.isfinite(ranges)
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
    if len(goal.frame_id) > MAX_FRAME_ID:
        problems.append(
            f"goal frame_id of {len(goal.frame_id)} characters (at most {MAX_FRAME_ID})"
        )
    elif odom_frame is not None and goal.frame_id not in ("", odom_frame):
        problems.append(f"goal frame {name(goal.frame_id)}, expected {odom_frame!r} (tf off)")
    return problems

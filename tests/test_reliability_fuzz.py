"""Reliability suite, part 1: property-based fuzzing of every decoder and of the runtime's input
path (``Stream.offer_bytes`` -> validation -> the LL/PEW/HL ticks).

What ``tests/test_messages.py`` already fuzzes (random bytes and byte-level corruption of one
sample per kind, every truncation) is not repeated. Here the inputs are *well typed*: valid CDR
of each ROS type with arbitrary field values (generated from the typestore's own field
definitions, so every decoder is reached with every field at its extremes), and near-valid
sensor messages whose fault is known by construction (wrong beam count, NaN/inf ranges,
wrong image size or encoding, wrong frame, huge values, empty arrays, reordered stamps). The
expected verdict (valid / invalid / undecodable) comes from the construction, never from the
code under test, so the counters in ``Stream.counts()`` and in diagnostics are checked exactly.

Default runs keep example counts modest (the fast suite); the ``*_many`` twins marked ``slow``
run 10-20x more. Set ``PEW_FUZZ_REPORT=FILE`` to append how many payloads each test fed
(docs/reliability.md quotes those figures).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import string
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig, SensorsConfig, TfConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.ros import MESSAGE_TYPES, TYPESTORE
from pew_runtime.wire.stamps import time_to_stamp
from pew_runtime.wire.types import (
    IMAGE_CHANNELS,
    Clock,
    DecodeError,
    EncodeError,
    GoalPose,
    Image,
    Odometry,
    Scan,
)
from pew_runtime.wire.validate import MAX_POSITION_M, TWIST_MARGIN

SPEC = DEFAULT_SPEC
LIDAR = SPEC.lidar
CAM = SPEC.camera
REPO = Path(__file__).resolve().parent.parent
HEALTH = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
# 1e300 m poses overflow float32 observations on purpose; numpy's warning about it is expected.
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

FED: Counter[str] = Counter()  # payloads fed per test, for the figures in docs/reliability.md


@pytest.fixture(scope="module", autouse=True)
def _report_counts() -> Iterator[None]:
    yield
    path = os.environ.get("PEW_FUZZ_REPORT")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps(dict(FED)) + "\n")


def fuzz(fast: int, slow: int, **strategies: Any) -> Callable[[Callable[..., None]], tuple]:
    """One property as two tests: ``fast`` examples by default, ``slow`` under -m slow."""

    def make(body: Callable[..., None]) -> tuple:
        def run(n: int) -> Callable[..., None]:
            s = settings(max_examples=n, deadline=None, suppress_health_check=HEALTH)
            return s(given(**strategies)(body))

        return run(fast), pytest.mark.slow(run(slow))

    return make


# ----------------------------------------------------------------------------------------------
# Well-typed CDR of any ROS type, from the typestore's field definitions
# ----------------------------------------------------------------------------------------------

_INT_RANGES = {
    "bool": None,
    "byte": (-128, 127),  # rosbags packs ROS 2 byte as signed
    "char": (0, 255),
    "uint8": (0, 255),
    "int8": (-128, 127),
    "uint16": (0, 2**16 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint32": (0, 2**32 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint64": (0, 2**64 - 1),
    "int64": (-(2**63), 2**63 - 1),
}
# Frame ids and encodings that mean something, beside random text.
_NAMES = ["", "odom", "map", "base_link", "base_scan", "camera", "rgb8", "bgr8", "mono8", "16UC1"]
_TEXT = st.one_of(
    st.sampled_from(_NAMES), st.text(string.printable, max_size=12), st.text(max_size=6)
)
# Floats at their extremes: NaN, +-inf, huge, tiny, zero, ordinary.
_F64 = st.floats(allow_nan=True, allow_infinity=True)
_F32 = st.floats(allow_nan=True, allow_infinity=True, width=32)
_NP_DTYPES = {
    "float32": np.float32,
    "float64": np.float64,
    "uint8": np.uint8,
    "int8": np.int8,
    "uint16": np.uint16,
    "int16": np.int16,
    "uint32": np.uint32,
    "int32": np.int32,
    "uint64": np.uint64,
    "int64": np.int64,
}


def _base(kind: str) -> st.SearchStrategy[Any]:
    if kind == "string":
        return _TEXT
    if kind == "float64":
        return _F64
    if kind == "float32":
        return _F32
    if kind == "bool":
        return st.booleans()
    lo, hi = _INT_RANGES[kind]
    # Bias towards the edges and small values (sizes, counts, offsets)
    small = st.integers(max(lo, 0), min(hi, 600))
    return st.one_of(st.sampled_from([lo, hi, 0, 1]), st.integers(lo, hi), small)


@st.composite
def _numeric_array(draw: st.DrawFn, kind: str, length: int | None) -> np.ndarray:
    n = draw(st.sampled_from([0, 1, 2, 9, 45, 359, 360, 361])) if length is None else length
    dtype = _NP_DTYPES[kind]
    if draw(st.booleans()) or n > 64:
        # Large arrays from a seeded generator: hypothesis would be slow drawing each element.
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        if np.issubdtype(dtype, np.floating):
            arr = rng.standard_normal(n) * draw(st.sampled_from([1.0, 1e3, 1e30]))
            arr[rng.random(n) < draw(st.sampled_from([0.0, 0.1, 1.0]))] = draw(
                st.sampled_from([np.nan, np.inf, -np.inf])
            )
            with np.errstate(over="ignore"):
                return arr.astype(dtype)
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, n, dtype=dtype, endpoint=True)
    return np.array(draw(st.lists(_base(kind), min_size=n, max_size=n)), dtype=dtype)


def _field(node: tuple[Any, Any]) -> st.SearchStrategy[Any]:
    nodetype, details = node
    name = getattr(nodetype, "name", str(nodetype))
    if name == "BASE":
        return _base(details[0])
    if name == "NAME":
        return ros_message(details)
    inner, length = details
    if inner[0].name == "BASE" and inner[1][0] in _NP_DTYPES:
        return _numeric_array(inner[1][0], length if name == "ARRAY" else None)
    size = {"min_size": length, "max_size": length} if name == "ARRAY" else {"max_size": 3}
    return st.lists(_field(inner), **size)


def ros_message(typename: str) -> st.SearchStrategy[Any]:
    """Any instance of a ROS message type the typestore knows, fields at random."""
    cls = TYPESTORE.types[typename]
    fields = TYPESTORE.fielddefs[typename][1]
    return st.builds(cls, **{fname: _field(node) for fname, node in fields})


ROS_KINDS = {kind.ROS_TYPE: kind for kind in MESSAGE_TYPES}


def _stamp_of(ros: Any) -> float | None:
    header = getattr(ros, "header", None)
    time = header.stamp if header is not None else getattr(ros, "clock", None)
    return None if time is None else time_to_stamp(time.sec, time.nanosec)


@st.composite
def typed_payload(draw: st.DrawFn) -> tuple[type, Any, bytes]:
    ros_type = draw(st.sampled_from(sorted(ROS_KINDS)))
    ros = draw(ros_message(ros_type))
    little = draw(st.booleans())
    data = bytes(TYPESTORE.serialize_cdr(ros, ros_type, little_endian=little))
    return ROS_KINDS[ros_type], ros, data


def _decoders_accept_any_well_typed_message(payload: tuple[type, Any, bytes]) -> None:
    kind, ros, data = payload
    FED["typed_decode"] += 1
    try:
        msg = decode(kind, data)
    except DecodeError:
        return  # refused, as documented (inconsistent image sizes, layouts, joint lists)
    assert isinstance(msg, kind)
    stamp = _stamp_of(ros)
    if stamp is not None:
        assert msg.stamp == stamp  # the stamp a command will echo is the one that was sent
    try:  # what the runtime decoded it can always try to send on (diagnostics, echoes)
        again = encode(msg)
    except EncodeError:
        return
    assert isinstance(decode(kind, again), kind)


test_decoders_accept_any_well_typed_message, test_decoders_accept_any_well_typed_message_many = (
    fuzz(300, 5000, payload=typed_payload())(_decoders_accept_any_well_typed_message)
)


def test_typed_strategy_reaches_every_message_type() -> None:
    # A guard on the generator itself: it must cover every decoder the runtime has.
    assert set(ROS_KINDS.values()) == set(MESSAGE_TYPES)
    for ros_type in ROS_KINDS:
        assert TYPESTORE.fielddefs[ros_type][1], ros_type  # a type the generator can build


# ----------------------------------------------------------------------------------------------
# Near-valid sensor messages with a verdict known by construction
# ----------------------------------------------------------------------------------------------

VALID, INVALID, UNDECODABLE = "valid", "invalid", "undecodable"


def _junk(draw: st.DrawFn, good: bytes) -> bytes:
    """Undecodable by construction: a strict prefix of a valid payload (CDR needs every field;
    test_messages checks every truncation), or fewer than 8 bytes of anything."""
    if draw(st.booleans()):
        return good[: draw(st.integers(0, len(good) - 1))]
    return draw(st.binary(max_size=7))


@st.composite
def _ranges(draw: st.DrawFn, n: int, *, need_finite: bool) -> np.ndarray:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([0.0, 0.01, 1.0, 5.6, 100.0, 1e30, 3e38]))
    r = (rng.random(n) * scale).astype(np.float32)
    holes = rng.random(n) < draw(st.sampled_from([0.0, 0.3, 0.99]))
    r[holes] = rng.choice(np.array([np.nan, np.inf, -np.inf], np.float32), int(holes.sum()))
    if need_finite and n and not np.isfinite(r).any():
        r[rng.integers(n)] = np.float32(scale)
    return r


@st.composite
def scan_case(draw: st.DrawFn, stamp: float) -> tuple[str, bytes]:
    """(expected verdict, payload) for the scan stream."""
    n = LIDAR.beams
    frame = draw(_TEXT)  # scan frames are not checked: the lidar is where the spec says
    good = Scan.for_spec(stamp, draw(_ranges(n, need_finite=True)), SPEC, frame_id=frame)
    if draw(st.booleans()):
        good.intensities = np.ones(n, np.float32)
    fault = draw(
        st.sampled_from(
            [
                "none",
                "none",
                "open",
                "beams",
                "dead",
                "negative",
                "angle_min",
                "increment",
                "intensities",
            ]
        )
    )
    msg = good
    if fault == "beams":  # empty, short, long
        m = draw(st.sampled_from([0, 1, 40, n - 1, n + 1, 720]))
        msg = Scan.for_spec(stamp, draw(_ranges(m, need_finite=True)), SPEC, frame_id=frame)
    elif fault == "dead":  # every beam NaN: the lidar measured nothing at all
        msg.ranges = np.full(n, np.nan, np.float32)
    elif fault == "open":  # nothing within range (+inf: REP 117's no return) is a valid scan
        msg.ranges = np.full(n, np.inf, np.float32)
    elif fault == "negative":
        msg.ranges[draw(st.integers(0, n - 1))] = -draw(st.sampled_from([1e-3, 0.5, 3.0, 1e30]))
    elif fault == "angle_min":
        msg.angle_min += draw(st.sampled_from([-1.0, 1e-3, math.pi]))
    elif fault == "increment":
        msg.angle_increment *= draw(st.sampled_from([0.5, 1.01, -1.0]))
    elif fault == "intensities":
        msg.intensities = np.ones(draw(st.sampled_from([1, n - 1, n + 1])), np.float32)
    data = encode(msg)
    if draw(st.integers(0, 5)) == 0:
        return UNDECODABLE, _junk(draw, data)
    return (VALID if fault in ("none", "open") else INVALID), data


@st.composite
def image_case(draw: st.DrawFn, stamp: float) -> tuple[str, bytes]:
    h, w = CAM.height, CAM.width
    fault = draw(
        st.sampled_from(["none", "none", "size", "encoding", "bad_encoding", "step", "length"])
    )
    frame = draw(_TEXT)
    fill = draw(st.integers(0, 255))
    if fault in ("none", "step", "length"):
        msg = Image(stamp, np.full((h, w, 3), fill, np.uint8), frame_id=frame)
    elif fault == "size":
        hh, ww = draw(st.sampled_from([(h, w // 2), (h * 2, w), (1, 1), (h - 1, w), (w, h + 1)]))
        msg = Image(stamp, np.full((hh, ww, 3), fill, np.uint8), frame_id=frame)
    else:
        encoding = draw(st.sampled_from(sorted(set(IMAGE_CHANNELS) - {"rgb8"})))
        ch = IMAGE_CHANNELS[encoding]
        hh, ww = draw(st.sampled_from([(h, w), (4, 4)]))
        msg = Image(stamp, np.full((hh, ww, ch), fill, np.uint8), encoding, frame_id=frame)
    data = encode(msg)
    if fault in ("bad_encoding", "step", "length"):
        # Raw ROS images the codec refuses: an encoding nobody can lay out as 8-bit channels,
        # a row step shorter than a row, or a data size that is not height * step.
        ros = TYPESTORE.deserialize_cdr(data, Image.ROS_TYPE)
        if fault == "bad_encoding":
            ros.encoding = draw(st.sampled_from(["16UC1", "32FC1", "", "RGB8", "yuv422"]))
        elif fault == "step":
            ros.step = ros.width * 3 - draw(st.integers(1, ros.width * 3))
        else:
            ros.data = ros.data[: -draw(st.integers(1, 100))]
        data = bytes(TYPESTORE.serialize_cdr(ros, Image.ROS_TYPE))
        return UNDECODABLE, data
    if draw(st.integers(0, 7)) == 0:
        return UNDECODABLE, _junk(draw, data)
    return (VALID if fault in ("none", "open") else INVALID), data


_FINITE = st.one_of(
    st.floats(-1e3, 1e3), st.sampled_from([0.0, -0.0, 1e300, -1e300, 5e-324, 1.7e308])
)
_NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf])


@st.composite
def odom_case(draw: st.DrawFn, stamp: float) -> tuple[str, bytes]:
    values = {n: draw(_FINITE) for n in ("x", "y", "vx", "vy", "wz")}
    values["yaw"] = draw(st.floats(-10.0, 10.0))
    bad = draw(st.sets(st.sampled_from(sorted(values)), max_size=3))
    for name in bad:
        # A NaN yaw is a NaN quaternion on the wire (an infinite one cannot be encoded).
        values[name] = math.nan if name == "yaw" else draw(_NONFINITE)
    frames = {"frame_id": draw(_TEXT), "child_frame_id": draw(_TEXT)}
    data = encode(Odometry(stamp, **values, **frames))
    if draw(st.integers(0, 7)) == 0:
        return UNDECODABLE, _junk(draw, data)
    return (INVALID if bad or _odom_out_of_bounds(values) else VALID), data


def _odom_out_of_bounds(v: dict[str, float]) -> bool:
    """The documented bounds (docs/reliability.md, "Input bounds"): a pose within
    MAX_POSITION_M, a twist within TWIST_MARGIN times the spec robot's top speeds."""
    robot = SPEC.robot
    return (
        max(abs(v["x"]), abs(v["y"])) > MAX_POSITION_M
        or math.hypot(v["vx"], v["vy"]) > TWIST_MARGIN * robot.max_linear_speed
        or abs(v["wz"]) > TWIST_MARGIN * robot.max_angular_speed
    )


@st.composite
def goal_case(draw: st.DrawFn, stamp: float) -> tuple[str, bytes]:
    x, y = draw(_FINITE), draw(_FINITE)
    frame = draw(st.sampled_from(["", "odom", "odom", "map", "base_link", "odom "]))
    nonfinite = draw(st.booleans()) and draw(st.booleans())
    if nonfinite:
        x = draw(_NONFINITE)
    yaw = draw(st.one_of(_FINITE, st.just(math.nan)))
    data = encode(GoalPose(stamp, x, y, yaw=yaw, frame_id=frame))
    # The wire carries a quaternion: a yaw too large for sin/cos to keep is still a finite one.
    nonfinite = nonfinite or math.isnan(yaw)
    far = max(abs(x), abs(y)) > MAX_POSITION_M
    if draw(st.integers(0, 7)) == 0:
        return UNDECODABLE, _junk(draw, data)
    return (INVALID if nonfinite or far or frame not in ("", "odom") else VALID), data


@st.composite
def clock_case(draw: st.DrawFn, stamp: float) -> tuple[str, bytes]:
    data = encode(Clock(stamp))
    if draw(st.integers(0, 7)) == 0:
        return UNDECODABLE, _junk(draw, data)
    return VALID, data


CASES = {
    "scan": scan_case,
    "image": image_case,
    "odom": odom_case,
    "goal": goal_case,
    "clock": clock_case,
}
ORDERED = ("scan", "image", "odom")  # streams that refuse reordered and duplicated stamps


@st.composite
def stream_feed(draw: st.DrawFn) -> tuple[str, list[tuple[float, str, bytes]]]:
    """One stream and a sequence of (stamp, verdict, payload) for it. Stamps mostly increase,
    sometimes repeat or go back: the verdict of those is decided in the test, which knows what
    the stream has accepted so far."""
    name = draw(st.sampled_from(sorted(CASES)))
    n = draw(st.integers(1, 25))
    stamps, t = [], 100.0
    for _ in range(n):
        t += draw(st.sampled_from([0.1, 0.1, 0.1, 0.0, -0.05, -50.0, 0.02]))
        stamps.append(round(t, 6))
    return name, [(s, *draw(CASES[name](s))) for s in stamps]


# The verdicts above are the strict contract: the spec's own sensor layout, goals in the odom
# frame. What sensors.adapt and tf change (other layouts resampled, other frames waited for)
# is tested in test_sensor_adapt and test_tf.
STRICT = RuntimeConfig(sensors=SensorsConfig(adapt=False), tf=TfConfig(enabled=False))


def _as_reported(msg: Any) -> Any:
    """What the runtime keeps of a valid message: a scan's finite readings outside its own
    [range_min, range_max], or 0.0, are no return (+inf); everything else as decoded."""
    if not isinstance(msg, Scan):
        return msg
    r = np.asarray(msg.ranges, np.float32)
    lo, hi = np.float32(msg.range_min), np.float32(msg.range_max)
    out = r.copy()
    out[np.isfinite(r) & (r >= 0) & ((r == 0) | (r < lo) | (r > hi))] = np.inf
    return dataclasses.replace(msg, ranges=out)


def _feeds_are_counted_exactly(feed: tuple[str, list[tuple[float, str, bytes]]]) -> None:
    name, items = feed
    clock = FakeClock(start=1000.0)  # time stands still: every reorder is within the window
    inputs = Inputs.create(SPEC, STRICT, clock)
    stream = inputs.streams()[name]
    want = Counter()
    newest, last_valid = -math.inf, None
    for stamp, verdict, payload in items:
        if verdict == VALID and name in ORDERED and newest > -math.inf:
            # Time stands still, so the topic's time line is the newest valid stamp: one more
            # than inputs.stamp_window_s away is off it, one not newer is out of order.
            if abs(stamp - newest) > STRICT.inputs.stamp_window_s:
                verdict = "off_time_line"
            elif stamp <= newest:
                verdict = "out_of_order"
        if verdict == VALID:
            newest, last_valid = stamp, payload
        want[verdict] += 1
        stream.offer_bytes(payload)
        FED["stream_feed"] += 1
    counts = stream.counts()
    assert counts == {
        "received": len(items),
        "valid": want[VALID],
        "undecodable": want[UNDECODABLE],
        "invalid": want[INVALID] + want["out_of_order"] + want["off_time_line"],
        "out_of_order": want["out_of_order"],
        "off_time_line": want["off_time_line"],
        "time_lines": 0,
    }
    latest = stream.latest()
    if last_valid is None:
        assert latest is None  # nothing bad ever becomes "the newest valid sample"
    else:
        assert latest is not None and latest.value == _as_reported(decode(stream.kind, last_valid))
        assert latest.seq == want[VALID]
    if want[UNDECODABLE] + want[INVALID] + want["out_of_order"] + want["off_time_line"]:
        assert stream.last_problem
    # The same figures reach diagnostics, where an operator reads them.
    rt = Runtime(_stubs(), inputs, _NullOutputs(), SPEC, STRICT, clock=clock)
    values = next(s for s in rt.diagnostics_message().status if s.name.endswith("inputs")).values
    for key, value in counts.items():
        assert values[f"{name}_{key}"] == str(value)


test_feeds_are_counted_exactly, test_feeds_are_counted_exactly_many = fuzz(
    200, 3000, feed=stream_feed()
)(_feeds_are_counted_exactly)


def _random_bytes_on_every_stream(chunks: list[tuple[str, bytes]]) -> None:
    inputs = Inputs.create(SPEC, RuntimeConfig(), FakeClock())
    streams = inputs.streams()
    sent = Counter()
    refused = Counter()
    for name, payload in chunks:
        try:
            decode(streams[name].kind, payload)
        except DecodeError:
            refused[name] += 1
        streams[name].offer_bytes(payload)  # never raises, whatever the bytes
        sent[name] += 1
        FED["random_bytes"] += 1
    for name, stream in streams.items():
        c = stream.counts()
        assert c["received"] == sent[name]
        assert c["undecodable"] == refused[name]
        assert c["valid"] + c["invalid"] + c["undecodable"] == sent[name]


_CDR_HEADERS = st.sampled_from([b"", b"\x00\x01\x00\x00", b"\x00\x00\x00\x00", b"\x00\x03\x00\x00"])
_RANDOM = st.builds(lambda h, b: h + b, _CDR_HEADERS, st.binary(max_size=300))
test_random_bytes_on_every_stream, test_random_bytes_on_every_stream_many = fuzz(
    150, 3000, chunks=st.lists(st.tuples(st.sampled_from(sorted(CASES)), _RANDOM), max_size=20)
)(_random_bytes_on_every_stream)


# ----------------------------------------------------------------------------------------------
# The whole input path: random feeds into a runtime, ticking its loops in between
# ----------------------------------------------------------------------------------------------


class _NullOutputs:
    def __init__(self) -> None:
        self.sent: list[tuple[str, Any]] = []

    def put(self, topic: str, msg: Any) -> None:
        self.sent.append((topic, msg))

    def close(self) -> None:
        pass


class _Stub:
    def __init__(self, fn: Callable[..., dict[str, np.ndarray]]) -> None:
        self.fn = fn

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        return self.fn(**inputs)


def _stubs() -> dict[str, _Stub]:
    # The grid centre 1 m ahead, full speed ahead: whatever the inputs, as a policy might.
    return {
        "pew": _Stub(lambda rgb, occupancy: {"pew": np.full((1, 9, 5), 0.5, np.float32)}),
        "hl": _Stub(lambda obs: {"action": np.array([4]), "q_values": np.zeros((1, 23))}),
        "ll": _Stub(lambda obs: {"wheel_speeds": np.array([[99.0, -99.0]], np.float32)}),
    }


def _healthy(what: str, t: float) -> Any:
    if what == "scan":
        return Scan.for_spec(t, np.full(LIDAR.beams, 3.0, np.float32), SPEC)
    if what == "odom":
        return Odometry(t, 0.0, 0.0, 0.0)
    return Image(t, np.zeros((CAM.height, CAM.width, 3), np.uint8))


@st.composite
def runtime_events(draw: st.DrawFn) -> list[tuple[str, Any]]:
    """A timeline: good sensor data mixed with faults, clock advances and loop ticks."""
    events: list[tuple[str, Any]] = [("goal", encode(GoalPose(0.0, 3.0, 0.0)))]
    t = 0.0
    for _ in range(draw(st.integers(5, 40))):
        what = draw(
            st.sampled_from(["scan", "odom", "image", "goal", "tick", "tick", "wait", "cycle"])
        )
        if what == "cycle":  # one healthy control period: fresh data, then PEW, HL and LL
            t += 0.1
            for name in ("odom", "image", "scan"):
                events.append((name, encode(_healthy(name, t))))
            events += [("tick", "pew"), ("tick", "hl"), ("tick", "ll"), ("wait", 0.1)]
        elif what == "wait":
            dt = draw(st.sampled_from([0.02, 0.1, 0.6, 2.0]))
            events.append(("wait", dt))
            t += dt
        elif what == "tick":
            events.append(("tick", draw(st.sampled_from(["ll", "pew", "hl"]))))
        else:
            t += 0.01
            if what != "goal" and draw(st.booleans()):  # plenty of good data too
                good = _healthy(what, t)
                events.append((what, encode(good)))
            else:
                events.append((what, draw(CASES[what](round(t, 6)))[1]))
    return events


def _check_command(rt: Runtime, cmd: Any) -> None:
    limit = SPEC.robot.max_wheel_speed
    assert math.isfinite(cmd.left) and math.isfinite(cmd.right)
    assert abs(cmd.left) <= limit and abs(cmd.right) <= limit


def _runtime_survives_any_feed(models: dict[str, Any], events: list, strict: bool) -> None:
    clock = FakeClock()
    cfg = RuntimeConfig()
    out = _NullOutputs()
    rt = Runtime(models, Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    streams = rt.inputs.streams()
    ticks = {"ll": rt.ll_tick, "pew": rt.pew_tick, "hl": rt.hl_tick}
    for what, arg in events:
        if what == "wait":
            clock.advance(arg)
        elif what == "tick":
            if strict:
                ticks[arg](clock.now())  # stub models: validation alone must keep ticks whole
            else:
                errors = rt.counts["errors"]
                was = rt.state()
                rt.faults.run(arg, ticks[arg], clock.now(), arg != "pew")  # as the loops run them
                if rt.counts["errors"] > errors and arg != "pew":
                    # An error in the LL or HL fails the goal and commands zero at once.
                    cmds = [m for topic, m in out.sent if topic == "cmd_wheels"]
                    assert cmds and (cmds[-1].left, cmds[-1].right) == (0.0, 0.0)
                    if was in (NavState.NAVIGATING, NavState.STALE):
                        assert rt.state() == NavState.FAILED
        else:
            streams[what].offer_bytes(arg)
            FED["runtime_feed"] += 1
        for topic, msg in out.sent:
            if topic == "cmd_wheels":
                _check_command(rt, msg)
                FED["runtime_moving_commands"] += msg.left != 0.0 or msg.right != 0.0
        out.sent.clear()
        _, _, problem = rt.inputs_now(clock.now())
        if problem:  # stale, missing or invalid inputs: the next LL tick must command zero
            rt.ll_tick(clock.now())
            cmd = out.sent[-1][1]
            assert (cmd.left, cmd.right) == (0.0, 0.0)
            out.sent.clear()
    snap = rt.snapshot()
    if strict:
        assert snap["counts"]["errors"] == 0, snap["last_error"]
    FED["runtime_errors"] += snap["counts"]["errors"]
    assert sum(c["received"] for c in snap["inputs"].values()) == _fed(events)


def _fed(events: list) -> int:
    return sum(1 for what, _ in events if what not in ("wait", "tick"))


def _runtime_survives_any_feed_with_stub_models(events: list) -> None:
    _runtime_survives_any_feed(_stubs(), events, strict=True)


test_runtime_survives_any_feed_with_stub_models, test_runtime_survives_any_feed_many = fuzz(
    120, 2000, events=runtime_events()
)(_runtime_survives_any_feed_with_stub_models)


@pytest.fixture(scope="module")
def shipped_models() -> dict[str, Any]:
    from pew_runtime.contract.models import load_model_set

    if not (REPO / "models" / "manifest.json").exists():
        pytest.skip("no shipped models")
    return load_model_set(REPO / "models", SPEC)


@settings(max_examples=60, deadline=None, suppress_health_check=HEALTH)
@given(events=runtime_events())
def test_runtime_with_the_shipped_models_never_commands_nonsense(
    shipped_models: dict[str, Any], events: list
) -> None:
    # The real networks on fuzzed (but valid) inputs such as 1e300 m poses: whatever they
    # output, a command is finite and within the wheel limit, or the goal fails and it is zero.
    _runtime_survives_any_feed(shipped_models, events, strict=False)

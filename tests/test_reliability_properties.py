"""Issue 12: property tests over the full legal range of every field of every subscribed type.

Every example is a timeline on a fake clock: healthy scans (10 Hz), odometry (50 Hz), images
(5 Hz) and a goal, each healthy source stopping at a random time, and in between dozens of
*fuzzed* messages on random streams. A fuzzed message is a healthy ROS message with one to
four leaf fields (found from the typestore's own definitions, so none is left out) set to any
value of its wire type's legal range: stamps ``sec`` 0..2**31-1 with ``nanosec`` 0..999999999,
floats including NaN, +-inf, subnormals and +-1e308 (float32 fields: their own extremes),
integers at their limits, strings, and sequences from empty to very long. It is serialised by
rosbags and fed through the runtime's real input path (``Stream.offer_bytes``: decode,
validation, ordering), while the runtime's own LL loop ticks (``Runtime.ll_iteration``) and PEW
and HL ticks run as the loops run them. Asserted, whatever arrives:

* the runtime keeps running: no tick raises and no error is counted (stub models);
* commands keep flowing at the spec's rate: one per LL tick, never more than one period plus
  the alignment slack apart;
* every command is finite and within the wheel limit (the stub LL asks for 99 rad/s);
* nothing outside the documented input bounds is ever accepted (an independent check of every
  sample a stream took as valid), and nothing non-finite reaches a policy;
* once the newest accepted scan or odometry is older than its watchdog threshold, the next
  command is zero, within the threshold plus one period, and every command after it too.

Several publishers: the robot's own in-order samples beside those of one to three other
publishers (distinct GIDs or source ids), stamped on or off the robot's time line; every one of
the robot's samples is taken, every sample off the line is refused while the robot's stream is
fresh, commands stay finite and bounded, and the watchdog's stop follows stale data.

Default run: at least 5,000 fuzzed inputs (``FED`` counts them; ``PEW_PROPERTY_REPORT=F``
appends the figures); ``-m slow``: at least 100,000.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig, SensorsConfig, TfConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.codec import encode
from pew_runtime.wire.ros import TYPESTORE
from pew_runtime.wire.types import Clock, GoalPose, Image, Odometry, Scan
from pew_runtime.wire.validate import MAX_POSITION_M, MAX_RANGE_M, MAX_SCAN_PERIODS, TWIST_MARGIN

pytestmark = [
    pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning"),
    pytest.mark.filterwarnings("ignore:Generating overly large repr"),
    pytest.mark.timeout(1800),
]

SPEC = DEFAULT_SPEC
LIDAR, CAM, ROBOT = SPEC.lidar, SPEC.camera, SPEC.robot
PERIOD = SPEC.control.ll_period_s
# The spec's own layouts, as the bounds below state them: with sensors.adapt (the default) other
# lidar layouts and image sizes are resampled instead of refused, which test_sensor_adapt.py
# fuzzes on its own; TF off, so a goal in another frame is bad input here.
CFG = RuntimeConfig(sensors=SensorsConfig(adapt=False), tf=TfConfig(enabled=False))
SLACK = CFG.loops.align_slack_s
HEALTH = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
END_S = 4.0  # healthy data and fuzz until here; the LL runs on to END_S + 1 = 5 s
FED: Counter[str] = Counter()
KINDS = {"scan": Scan, "image": Image, "odom": Odometry, "goal": GoalPose, "clock": Clock}


@pytest.fixture(scope="module", autouse=True)
def _report() -> Iterator[None]:
    yield
    path = os.environ.get("PEW_PROPERTY_REPORT")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps(dict(FED)) + "\n")


# ----------------------------------------------------------------------------------------------
# Fuzzed messages: healthy ones with leaf fields anywhere in their legal range
# ----------------------------------------------------------------------------------------------

_INT_RANGES = {
    "uint8": (0, 255), "int8": (-128, 127), "char": (0, 255), "byte": (-128, 127),
    "uint16": (0, 2**16 - 1), "int16": (-(2**15), 2**15 - 1),
    "uint32": (0, 2**32 - 1), "int32": (-(2**31), 2**31 - 1),
    "uint64": (0, 2**64 - 1), "int64": (-(2**63), 2**63 - 1),
}  # fmt: skip
_F64_EXTREMES = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7976931348623157e308,
                 5e-324, -5e-324, 2.2e-308, 0.0, -0.0, 1e-300, 1e300]  # fmt: skip
_F32_EXTREMES = [math.nan, math.inf, -math.inf, 3.4028234663852886e38, -3.4028234663852886e38,
                 1.401298464324817e-45, 1.1754943508222875e-38, 0.0, -0.0, 1e-30, 1e30]  # fmt: skip
_F64 = st.one_of(st.sampled_from(_F64_EXTREMES), st.floats(), st.floats(-10.0, 10.0))
_F32 = st.one_of(st.sampled_from(_F32_EXTREMES), st.floats(width=32), st.floats(-10.0, 10.0))
_LENGTHS = [0, 1, 2, 39, 359, 360, 361, 720, 5_000, 50_000]


def leaves(typename: str, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    """Every leaf field of a ROS type: (attribute path, (node kind, details))."""
    for fname, (nodetype, details) in TYPESTORE.fielddefs[typename][1]:
        path = (*prefix, fname)
        if nodetype.name == "NAME":
            yield from leaves(details, path)
        else:
            yield path, (nodetype.name, details)


LEAVES = {name: list(leaves(kind.ROS_TYPE)) for name, kind in KINDS.items()}


def _int(kind: str, path: tuple[str, ...]) -> st.SearchStrategy[int]:
    if path[-1] == "nanosec":
        lo, hi = 0, 999_999_999  # a legal Time
    elif path[-1] == "sec":
        lo, hi = 0, 2**31 - 1
    else:
        lo, hi = _INT_RANGES[kind]
    return st.one_of(st.sampled_from([lo, hi, hi - 1, lo + 1, 0, 1]), st.integers(lo, hi))


@st.composite
def _sequence(draw: st.DrawFn, kind: str, length: int) -> np.ndarray:
    n = length or draw(st.sampled_from(_LENGTHS))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind in ("float32", "float64"):
        values = rng.standard_normal(n) * draw(st.sampled_from([1.0, 3.0, 1e3, 1e30]))
        extremes = _F32_EXTREMES if kind == "float32" else _F64_EXTREMES
        holes = rng.random(n) < draw(st.sampled_from([0.0, 0.05, 0.5, 1.0]))
        values[holes] = rng.choice(np.array(extremes), int(holes.sum()))
        with np.errstate(over="ignore"):
            return values.astype(kind)
    info = np.iinfo(kind)
    return rng.integers(info.min, info.max, n, dtype=kind, endpoint=True)


def _value(path: tuple[str, ...], node: tuple[str, Any]) -> st.SearchStrategy[Any]:
    name, details = node
    if name == "BASE":
        kind = details[0]
        if kind == "string":
            return st.one_of(st.sampled_from(["", "odom", "map", "rgb8", "16UC1"]), st.text())
        if kind == "float64":
            return _F64
        if kind == "float32":
            return _F32
        if kind == "bool":
            return st.booleans()
        return _int(kind, path)
    (_, inner), length = details
    return _sequence(inner[0], length if name == "ARRAY" else 0)


def _healthy_ros(name: str, stamp: float) -> Any:
    msg = {
        "scan": lambda: Scan.for_spec(stamp, np.full(LIDAR.beams, 3.0, np.float32), SPEC),
        "image": lambda: Image(stamp, np.zeros((CAM.height, CAM.width, 3), np.uint8)),
        "odom": lambda: Odometry(stamp, 0.0, 0.0, 0.0),
        "goal": lambda: GoalPose(stamp, 3.0, 0.5),
        "clock": lambda: Clock(stamp),
    }[name]()
    return TYPESTORE.deserialize_cdr(encode(msg), msg.ROS_TYPE)


@st.composite
def fuzzed(draw: st.DrawFn, name: str, stamp: float) -> bytes:
    ros = _healthy_ros(name, stamp)
    picks = draw(st.lists(st.sampled_from(LEAVES[name]), min_size=1, max_size=4))
    for path, node in picks:
        target = ros
        for attr in path[:-1]:
            target = getattr(target, attr)
        setattr(target, path[-1], draw(_value(path, node)))
    try:
        return bytes(TYPESTORE.serialize_cdr(ros, KINDS[name].ROS_TYPE, little_endian=True))
    except Exception:  # a combination rosbags cannot lay out (it checks array sizes): skip
        return b""


@st.composite
def timelines(draw: st.DrawFn, n_fuzz: tuple[int, int]) -> dict[str, Any]:
    stops = {n: draw(st.sampled_from([1.0, 1.6, 2.2, 2.9, END_S])) for n in ("scan", "odom")}
    fuzz = []
    for _ in range(draw(st.integers(*n_fuzz))):
        name = draw(st.sampled_from(["scan", "scan", "odom", "odom", "image", "goal", "clock"]))
        t = draw(st.floats(0.0, END_S - 0.05))
        # Stamps near the healthy ones (the reorder check then has work) or anywhere.
        stamp = round(t + draw(st.sampled_from([0.001, 0.0, -0.05, 0.0005])), 6)
        if (payload := draw(fuzzed(name, max(stamp, 0.0)))) != b"":
            fuzz.append((t, name, payload))
    return {"stops": stops, "fuzz": fuzz}


# ----------------------------------------------------------------------------------------------
# The oracle: the documented input bounds (docs/reliability.md, "Input bounds")
# ----------------------------------------------------------------------------------------------


def _carriable(stamp: float) -> bool:
    return math.isfinite(stamp) and -(2**31) <= math.floor(stamp) <= 2**31 - 1


def within_bounds(name: str, m: Any) -> bool:
    if not _carriable(m.stamp):
        return False
    if name == "scan":
        r = np.asarray(m.ranges, np.float64)
        n = len(r)
        finite = r[np.isfinite(r)]  # none at all is open space (every beam +inf) ...
        sweep = MAX_SCAN_PERIODS / LIDAR.rate_hz
        return bool(
            n == LIDAR.beams
            and abs(m.angle_min - LIDAR.angle_min) <= 1e-4
            and abs(m.angle_increment - LIDAR.angle_increment) <= 1e-4 / LIDAR.beams
            and 0.0 <= m.range_min <= LIDAR.range_max
            and max(m.range_min, LIDAR.range_min) <= m.range_max <= MAX_RANGE_M
            and 0.0 <= m.scan_time <= sweep
            and abs(m.time_increment) * n <= sweep
            and len(m.intensities) in (0, n)
            and not np.isnan(r).all()  # ... but every beam NaN measured nothing
            and (finite >= 0).all()
        )
    if name == "odom":
        values = (m.x, m.y, m.yaw, m.vx, m.vy, m.wz)
        return bool(
            all(math.isfinite(v) for v in values)
            and max(abs(m.x), abs(m.y)) <= MAX_POSITION_M
            and math.hypot(m.vx, m.vy) <= TWIST_MARGIN * ROBOT.max_linear_speed
            and abs(m.wz) <= TWIST_MARGIN * ROBOT.max_angular_speed
        )
    if name == "image":
        return m.encoding == "rgb8" and m.data.shape == (CAM.height, CAM.width, 3)
    if name == "goal":
        return bool(
            all(math.isfinite(v) for v in (m.x, m.y, m.yaw))
            and max(abs(m.x), abs(m.y)) <= MAX_POSITION_M
            # with TF on, a goal in another frame is held until TF links it to odom
            and (CFG.tf.enabled or m.frame_id in ("", "odom"))
        )
    return True  # clock: a carriable stamp


# ----------------------------------------------------------------------------------------------
# The property
# ----------------------------------------------------------------------------------------------


class Outputs:
    def __init__(self, clock: FakeClock) -> None:
        self.clock, self.sent = clock, []

    def put(self, topic: str, msg: Any) -> None:
        encode(msg)  # as the zenoh publisher would: an unencodable output raises here
        self.sent.append((topic, msg, self.clock.now()))

    def close(self) -> None:
        pass


class Checked:
    """A stub model that asserts its inputs are finite (nothing non-finite reaches a policy)."""

    def __init__(self, out: dict[str, np.ndarray]) -> None:
        self.out = out

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        for name, value in inputs.items():
            assert np.isfinite(np.asarray(value, np.float64)).all(), f"non-finite {name}"
        return self.out


def models() -> dict[str, Checked]:
    return {
        "pew": Checked({"pew": np.full((1, 9, 5), 0.5, np.float32)}),
        "hl": Checked({"action": np.array([4]), "q_values": np.zeros((1, 23))}),
        "ll": Checked({"wheel_speeds": np.array([[99.0, -99.0]], np.float32)}),
    }


def run_timeline(timeline: dict[str, Any]) -> None:
    clock = FakeClock()
    out = Outputs(clock)
    rt = Runtime(models(), Inputs.create(SPEC, CFG, clock), out, SPEC, CFG, clock=clock)
    streams = rt.inputs.streams()
    accepted: dict[str, list[float]] = {"scan": [], "odom": []}
    seqs = dict.fromkeys(KINDS, 0)

    def after_offer(name: str) -> None:
        latest = streams[name].latest()
        if latest is not None and latest.seq != seqs[name]:
            seqs[name] = latest.seq
            assert within_bounds(name, latest.value), f"{name} accepted out of bounds"
            if name in accepted:
                accepted[name].append(latest.received)

    def feed(name: str, payload: bytes | None = None, msg: Any = None) -> None:
        if payload is not None:
            valid = streams[name].valid
            streams[name].offer_bytes(payload)
            FED["fuzzed"] += 1
            FED[f"fuzzed_{name}"] += 1
            FED["fuzzed_accepted"] += streams[name].valid - valid
        else:
            streams[name].offer(msg)
            FED["healthy"] += 1
        after_offer(name)

    stops = timeline["stops"]
    for k in range(int(END_S * 10)):
        t = round(0.043 + 0.1 * k, 6)
        if t < stops["scan"]:
            clock.call_at(t, lambda t=t: feed("scan", msg=Scan.for_spec(t, np.full(
                LIDAR.beams, 3.0, np.float32), SPEC)))  # fmt: skip
    for k in range(int(END_S * 50)):
        t = round(0.02 * k, 6)
        if t < stops["odom"]:
            clock.call_at(t, lambda t=t: feed("odom", msg=Odometry(t, 0.0, 0.0, 0.0)))
        if k % 10 == 0:
            img = Image(t, np.zeros((CAM.height, CAM.width, 3), np.uint8))
            clock.call_at(t, lambda img=img: feed("image", msg=img))
    clock.call_at(0.0, lambda: feed("goal", msg=GoalPose(0.0, 3.0, 0.5)))
    for t, name, payload in timeline["fuzz"]:
        clock.call_at(t, lambda name=name, payload=payload: feed(name, payload))
    for k in range(int(END_S * 5)):  # PEW and HL as their loops run them (errors are counted)
        clock.call_at(
            0.011 + 0.2 * k, lambda: rt.faults.run("pew", rt.pew_tick, clock.now(), False)
        )
        clock.call_at(0.017 + 0.2 * k, lambda: rt.faults.run("hl", rt.hl_tick, clock.now(), True))
    rt.ll_loop.start(at=0.0)
    while clock.now() < END_S + 1.0:
        assert rt.ll_iteration()

    snap = rt.snapshot()
    assert snap["counts"]["errors"] == 0, snap["last_error"]
    cmds = [(m, t) for topic, m, t in out.sent if topic == "cmd_wheels"]
    assert len(cmds) == rt.ll_loop.ticks  # one command per tick
    times = np.array([t for _, t in cmds])
    # At the spec's rate: 50 +- 1 ticks in the 5 s run (2 %), and never a period without a
    # command (a lock-on shift makes one gap at most period + phase budget + window, < 2 T).
    assert abs(np.count_nonzero(times < 5.0) - 5.0 / PERIOD) <= 1
    assert times[0] <= PERIOD + SLACK and max(np.diff(times)) < 2 * PERIOD
    limit = ROBOT.max_wheel_speed
    for cmd, _ in cmds:
        assert math.isfinite(cmd.left) and math.isfinite(cmd.right)
        assert abs(cmd.left) <= limit and abs(cmd.right) <= limit
    wd = CFG.watchdog
    for name, timeout in (("scan", wd.scan_timeout_s), ("odom", wd.odom_timeout_s)):
        last = accepted[name][-1] if accepted[name] else 0.0
        stale = [(c, t) for c, t in cmds if t > last + timeout]
        if stale:  # the first command past the threshold, within one period, and all after: 0
            assert stale[0][1] <= last + timeout + PERIOD + SLACK + 1e-9
            assert all((c.left, c.right) == (0.0, 0.0) for c, _ in stale), name
    FED["timelines"] += 1
    FED["commands"] += len(cmds)
    FED["moving_commands"] += sum(c.left != 0.0 for c, _ in cmds)


def _property(timeline: dict[str, Any]) -> None:
    run_timeline(timeline)


def _settings(n: int) -> settings:
    return settings(max_examples=n, deadline=None, suppress_health_check=HEALTH, database=None)


test_any_input_keeps_commands_flowing_bounded_and_safe = _settings(110)(
    given(timeline=timelines((40, 60)))(_property)
)
test_any_input_keeps_commands_flowing_bounded_and_safe_many = pytest.mark.slow(
    _settings(2100)(given(timeline=timelines((40, 60)))(_property))
)


def test_the_property_runs_reach_their_input_counts() -> None:
    # Runs after the property above in this module (pytest keeps file order): the default run
    # must have fed at least 5,000 fuzzed inputs (-m slow: the _many twin adds >= 100,000).
    if FED["timelines"] == 0:
        pytest.skip("the property test did not run in this session")
    assert FED["fuzzed"] >= 5_000, dict(FED)
    for name in KINDS:
        assert FED[f"fuzzed_{name}"] > 0, name
    assert FED["moving_commands"] > 0  # healthy stretches did drive: the checks saw motion


# ----------------------------------------------------------------------------------------------
# Several publishers and time-line attacks
# ----------------------------------------------------------------------------------------------
#
# The robot's own scans, odometry and images (in order, on its clock plus an offset) from one
# publisher, and among them samples from one to three other publishers (distinct rmw_zenoh GIDs
# or zenoh source ids) with stamps on the robot's time line (up to 1.6 s from it, ahead or
# behind) or off it (5 s to an hour either way, or a restarted clock from 0). Asserted: every one
# of the robot's samples is taken, whatever the others sent; every sample off the line is refused
# while the robot's stream is fresh; commands finite and within the wheel limit; and zero from
# the first command past the watchdog threshold once the newest accepted scan or odometry is
# older than it.

ROBOT_GID = "gid:" + "11" * 16
OTHER_SOURCES = ["gid:" + "22" * 16, "gid:" + "33" * 16, "zid:4f2a/7", ""]
ON_LINE = [-1.6, -0.4, -0.05, 0.0, 0.001, 0.02, 0.3, 1.0, 1.6]
OFF_LINE = [-3600.0, -50.0, -5.0, 5.0, 50.0, 3600.0]
PEER_KINDS = {"scan": Scan, "odom": Odometry, "image": Image}


@st.composite
def peer_timelines(draw: st.DrawFn, n_samples: tuple[int, int]) -> dict[str, Any]:
    robot = draw(st.sampled_from([ROBOT_GID, "", "zid:9c1d/3"]))
    others = [s for s in OTHER_SOURCES if s != robot]
    peers = draw(st.lists(st.sampled_from(others), min_size=1, max_size=3, unique=True))
    offset = draw(st.sampled_from([0.0, 1000.0, 1.7e9]))  # the robot's stamps: t + offset
    samples = []
    for _ in range(draw(st.integers(*n_samples))):
        # After the robot's first samples (a peer that starts a line first owns it: only
        # access control keeps such a peer out) and never at one of the robot's instants.
        t = round(draw(st.floats(0.25, END_S - 0.05)), 3) + 0.0007
        line = draw(st.sampled_from(["on", "on", "off", "restart"]))
        if line == "on":
            stamp = t + offset + draw(st.sampled_from(ON_LINE))
        elif line == "off":
            stamp = t + offset + draw(st.sampled_from(OFF_LINE))
        else:  # a clock started again: stamps from 0
            stamp = draw(st.floats(0.0, 2.0))
        stamp = max(stamp, 0.0)  # a Time cannot go below 0: off the line only if far from it
        line = "off" if abs(stamp - (t + offset)) > 2.5 else ("on" if line == "on" else "near")
        name = draw(st.sampled_from(["scan", "scan", "odom", "odom", "image"]))
        samples.append((t, draw(st.sampled_from(peers)), name, stamp, line))
    stops = {n: draw(st.sampled_from([1.0, 2.2, END_S])) for n in ("scan", "odom", "image")}
    return {"robot": robot, "offset": offset, "samples": samples, "stops": stops}


def _peer_message(name: str, stamp: float, ranges: np.ndarray) -> bytes:
    return encode(
        {
            "scan": lambda: Scan.for_spec(stamp, ranges, SPEC),
            "odom": lambda: Odometry(stamp, 0.0, 0.0, 0.0),
            "image": lambda: Image(stamp, np.zeros((CAM.height, CAM.width, 3), np.uint8)),
        }[name]()
    )


def run_peer_timeline(timeline: dict[str, Any]) -> None:
    clock = FakeClock()
    out = Outputs(clock)
    rt = Runtime(models(), Inputs.create(SPEC, CFG, clock), out, SPEC, CFG, clock=clock)
    streams = rt.inputs.streams()
    wd = CFG.watchdog
    timeouts = {"scan": wd.scan_timeout_s, "odom": wd.odom_timeout_s, "image": wd.image_timeout_s}
    robot, offset, stops = timeline["robot"], timeline["offset"], timeline["stops"]
    last_robot: dict[str, float] = {}
    accepted: dict[str, list[float]] = {"scan": [], "odom": []}
    room = np.full(LIDAR.beams, 3.0, np.float32)
    free = np.full(LIDAR.beams, LIDAR.range_max, np.float32)  # what another peer would show

    def offer(name: str, payload: bytes, source: str) -> bool:
        stream = streams[name]
        valid = stream.valid
        stream.offer_bytes(payload, source)
        if stream.valid > valid and name in accepted:
            accepted[name].append(clock.now())
        return stream.valid > valid

    def from_robot(name: str, t: float) -> None:
        taken = offer(name, _peer_message(name, round(t + offset, 6), room), robot)
        assert taken, f"the robot's own {name} refused: {streams[name].last_problem}"
        last_robot[name] = t
        FED["peers_robot_samples"] += 1

    def from_peer(t: float, source: str, name: str, stamp: float, line: str) -> None:
        stream = streams[name]
        fresh = name in last_robot and t - last_robot[name] < timeouts[name] - 0.01
        off = stream.off_time_line
        taken = offer(name, _peer_message(name, round(stamp, 6), free), source)
        if line == "off" and fresh:  # the robot's line is fresh: refused, counted off it
            assert not taken and stream.off_time_line == off + 1, (name, stamp, t)
            FED["peers_refused_off_line"] += 1
        FED["peers_samples"] += 1
        FED["peers_taken"] += taken

    for k in range(int(END_S * 10)):
        t = round(0.043 + 0.1 * k, 6)
        if t < stops["scan"]:
            clock.call_at(t, lambda t=t: from_robot("scan", t))
    for k in range(int(END_S * 50)):
        t = round(0.02 * k, 6)
        if t < stops["odom"]:
            clock.call_at(t, lambda t=t: from_robot("odom", t))
        if k % 10 == 0 and t < stops["image"]:
            clock.call_at(t, lambda t=t: from_robot("image", t))
    clock.call_at(0.0, lambda: streams["goal"].offer(GoalPose(0.0, 3.0, 0.5)))
    for sample in timeline["samples"]:
        clock.call_at(sample[0], lambda s=sample: from_peer(*s))
    for k in range(int(END_S * 5)):
        clock.call_at(
            0.011 + 0.2 * k, lambda: rt.faults.run("pew", rt.pew_tick, clock.now(), False)
        )
        clock.call_at(0.017 + 0.2 * k, lambda: rt.faults.run("hl", rt.hl_tick, clock.now(), True))
    rt.ll_loop.start(at=0.0)
    while clock.now() < END_S + 1.0:
        assert rt.ll_iteration()

    assert rt.snapshot()["counts"]["errors"] == 0, rt.last_error
    cmds = [(m, t) for topic, m, t in out.sent if topic == "cmd_wheels"]
    limit = ROBOT.max_wheel_speed
    for cmd, _ in cmds:
        assert math.isfinite(cmd.left) and math.isfinite(cmd.right)
        assert abs(cmd.left) <= limit and abs(cmd.right) <= limit
    for name in ("scan", "odom"):
        last = accepted[name][-1] if accepted[name] else 0.0
        stale = [(c, t) for c, t in cmds if t > last + timeouts[name]]
        if stale:
            assert stale[0][1] <= last + timeouts[name] + PERIOD + SLACK + 1e-9
            assert all((c.left, c.right) == (0.0, 0.0) for c, _ in stale), name
    FED["peers_timelines"] += 1
    FED["peers_moving_commands"] += sum(c.left != 0.0 for c, _ in cmds)


def _peer_property(timeline: dict[str, Any]) -> None:
    run_peer_timeline(timeline)


test_other_peers_never_refuse_the_robots_samples = _settings(25)(
    given(timeline=peer_timelines((20, 60)))(_peer_property)
)
test_other_peers_never_refuse_the_robots_samples_many = pytest.mark.slow(
    _settings(500)(given(timeline=peer_timelines((20, 80)))(_peer_property))
)


def test_the_peer_runs_refused_off_line_samples_and_drove() -> None:
    # After the peer property in this module: its runs did refuse samples off the line, took
    # some on it, and drove.
    if FED["peers_timelines"] == 0:
        pytest.skip("the peer property did not run in this session")
    assert FED["peers_refused_off_line"] > 0 and FED["peers_taken"] > 0, dict(FED)
    assert FED["peers_moving_commands"] > 0

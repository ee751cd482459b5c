"""Issue 12, defects 1 and 3: no input value may silence the runtime or reach a policy unchecked.

* Defect 1: a legal but extreme stamp (``sec = 2**31 - 1, nanosec = 999999999``) rounds to a
  float no ``builtin_interfaces/Time`` can hold. Every stream refuses such a stamp at input
  (counted, reported), and a command whose stamp cannot be encoded goes out stamped with the
  runtime's own clock: no command, least of all a zero, depends on an input's stamp.
* Defect 3: every float field of every input type is checked for non-finite values and
  physical bounds (NaN used to pass ``abs(nan - x) > tol``); odometry faster than the spec's
  robot can move is refused instead of being fed to the LL.

Runtimes here are in-process under a fake clock, with outputs that encode every message as the
zenoh publisher does (an encoding failure raises where it would on the robot).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig, SensorsConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.ros import TYPESTORE
from pew_runtime.wire.types import Clock, GoalPose, Image, Message, Odometry, Scan, WheelCommand
from pew_runtime.wire.validate import validate_goal, validate_odometry, validate_scan

SPEC = DEFAULT_SPEC
OPEN_ROOM = np.full(SPEC.lidar.beams, 3.0, dtype=np.float32)
EXTREME = (2**31 - 1, 999_999_999)  # the largest legal builtin_interfaces/Time
PERIOD = SPEC.control.ll_period_s


class EncodingOutputs:
    """Outputs that put every message through the wire codec, as ``transport.Publisher`` does."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock, self.sent = clock, []

    def put(self, topic: str, msg: Message) -> None:
        data = encode(msg)  # raises EncodeError exactly where the robot's publisher would
        self.sent.append((topic, decode(type(msg), data), self.clock.now()))

    def close(self) -> None:
        pass

    def of(self, topic: str) -> list[tuple[Any, float]]:
        return [(m, t) for name, m, t in self.sent if name == topic]


class Stub:
    def __init__(self, fn: Callable[..., dict[str, np.ndarray]]) -> None:
        self.fn, self.inputs = fn, []

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        self.inputs.append({k: np.array(v) for k, v in inputs.items()})
        return self.fn(**inputs)


def stubs() -> dict[str, Stub]:
    return {
        "pew": Stub(lambda rgb, occupancy: {"pew": np.full((1, 9, 5), 0.5, np.float32)}),
        "hl": Stub(lambda obs: {"action": np.array([4]), "q_values": np.zeros((1, 23))}),
        "ll": Stub(lambda obs: {"wheel_speeds": np.array([[3.0, 3.0]], np.float32)}),
    }


def with_stamp(msg: Message, sec: int, nanosec: int) -> bytes:
    """``msg`` on the wire with a raw (sec, nanosec) stamp: any legal Time, even one whose float
    no Time can hold again."""
    ros = TYPESTORE.deserialize_cdr(encode(msg), msg.ROS_TYPE)
    time = ros.clock if isinstance(msg, Clock) else ros.header.stamp
    time.sec, time.nanosec = sec, nanosec
    return bytes(TYPESTORE.serialize_cdr(ros, msg.ROS_TYPE, little_endian=True))


def healthy(kind: str, t: float) -> Message:
    if kind == "scan":
        return Scan.for_spec(t, OPEN_ROOM, SPEC)
    if kind == "odom":
        return Odometry(t, 0.0, 0.0, 0.0)
    if kind == "image":
        return Image(t, np.zeros((SPEC.camera.height, SPEC.camera.width, 3), np.uint8))
    raise ValueError(kind)


def navigating_runtime(
    cfg: RuntimeConfig | None = None, models: dict[str, Stub] | None = None
) -> tuple[Runtime, EncodingOutputs, FakeClock]:
    """A runtime with a goal 5 m ahead and healthy scans (10 Hz), odometry (50 Hz), images
    (5 Hz) for 4 s; PEW and HL ticks at 5 Hz on the same fake clock."""
    clock = FakeClock()
    cfg = cfg or RuntimeConfig()
    out = EncodingOutputs(clock)
    rt = Runtime(models or stubs(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    s = rt.inputs
    for i in range(40):
        t = round(0.043 + 0.1 * i, 6)
        clock.call_at(t, lambda t=t: s.scan.offer_bytes(encode(healthy("scan", t))))
    for i in range(200):
        t = round(0.02 * i, 6)
        clock.call_at(t, lambda t=t: s.odom.offer_bytes(encode(healthy("odom", t))))
        if i % 10 == 0:
            clock.call_at(t, lambda t=t: s.image.offer_bytes(encode(healthy("image", t))))
    clock.call_at(0.0, lambda: s.goal.offer_bytes(encode(GoalPose(0.0, 5.0, 0.0))))
    for i in range(20):
        clock.call_at(0.01 + 0.2 * i, lambda: rt.faults.run("pew", rt.pew_tick, clock.now(), False))
        clock.call_at(0.015 + 0.2 * i, lambda: rt.faults.run("hl", rt.hl_tick, clock.now(), True))
    rt.ll_loop.start(at=0.0)
    return rt, out, clock


def run_until(rt: Runtime, clock: FakeClock, t: float) -> None:
    while clock.now() < t:
        assert rt.ll_iteration()


def assert_commands_never_stopped(out: EncodingOutputs, start: float, end: float) -> None:
    """A command every LL period (at most one period plus the alignment slack apart)."""
    times = [t for _, t in out.of("cmd_wheels") if start <= t <= end]
    assert times and times[0] - start <= PERIOD + 0.03 and end - times[-1] <= PERIOD + 0.03
    assert max(np.diff(times)) <= PERIOD + 0.03, np.diff(times)


# ----------------------------------------------------------------------------------------------
# Defect 1: extreme stamps
# ----------------------------------------------------------------------------------------------


def test_the_largest_legal_time_is_a_float_no_time_can_hold() -> None:
    # The premise of defect 1, pinned: the stamp decodes, but cannot be sent back.
    raw = with_stamp(healthy("scan", 0.0), *EXTREME)
    stamp = decode(Scan, raw).stamp
    assert stamp == 2.0**31
    with pytest.raises(ValueError):
        encode(WheelCommand(stamp, 0.0, 0.0))


@pytest.mark.parametrize("stream", ["scan", "odom", "image", "goal"])
def test_an_extreme_stamp_is_refused_and_commands_keep_flowing(stream: str) -> None:
    rt, out, clock = navigating_runtime()
    s = rt.inputs.streams()[stream]
    if stream == "goal":  # a new goal (new position), stamped at the edge of Time
        payload = with_stamp(GoalPose(0.0, -4.0, 2.0), *EXTREME)
    else:
        payload = with_stamp(healthy(stream, 0.0), *EXTREME)
    clock.call_at(1.01, lambda: s.offer_bytes(payload))
    run_until(rt, clock, 3.0)
    counts = s.counts()
    assert counts["invalid"] == 1 and "stamp cannot be carried" in s.last_problem
    snap = rt.snapshot()
    assert snap["counts"]["errors"] == 0, snap["last_error"]
    assert rt.state() == NavState.NAVIGATING  # nothing failed the goal
    assert_commands_never_stopped(out, 0.0, 3.0)
    cmds = out.of("cmd_wheels")
    assert any(c.left != 0.0 for c, t in cmds if t > 1.5)  # still driving after it
    assert rt.nav.goal is not None and tuple(rt.nav.goal) == (5.0, 0.0)  # goal not replaced
    assert snap["counts"]["unencodable_stamps"] == 0  # refused at input: nothing to replace


def test_an_extreme_scan_stamp_stops_nothing_in_lockstep_either() -> None:
    # Lockstep answers every scan arrival with its stamp, valid or not. An unencodable one is
    # answered with zero, stamped with the last stamp a command carried: the bridge waiting for
    # an answer is not left waiting, and no error fails the goal.
    clock = FakeClock()
    cfg = dataclasses.replace(
        RuntimeConfig(), sim=dataclasses.replace(RuntimeConfig().sim, enabled=True)
    )
    out = EncodingOutputs(clock)
    rt = Runtime(stubs(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    s = rt.inputs
    s.goal.offer(GoalPose(0.0, 4.0, 0.0))
    for step in range(6):
        t = round(0.1 * step, 6)
        s.clock.offer(Clock(t))
        s.odom.offer(Odometry(t, 0.0, 0.0, 0.0))
        s.image.offer(healthy("image", t))
        if step == 3:
            s.scan.offer_bytes(with_stamp(healthy("scan", t), *EXTREME))
        else:
            s.scan.offer(healthy("scan", t))
        assert rt.sim_step(wait_s=0.0)
    cmds = [c for c, _ in out.of("cmd_wheels")]
    assert len(cmds) == 6  # one answer per scan, the extreme one included
    assert (cmds[3].left, cmds[3].right) == (0.0, 0.0) and cmds[3].stamp == cmds[2].stamp
    snap = rt.snapshot()
    assert snap["counts"]["unencodable_stamps"] == 1
    assert snap["counts"]["errors"] == 0, snap["last_error"]


def test_a_zero_command_never_depends_on_the_stamp_being_encodable() -> None:
    # Whatever stamp the watchdog, a fault or the final stop would echo, the zero goes out.
    rt, out, clock = navigating_runtime()
    run_until(rt, clock, 1.0)
    rt.commands.answer_stamp = 2.0**31  # as if some path had kept an unencodable stamp
    before = len(out.of("cmd_wheels"))
    rt.faults.fault("test", RuntimeError("injected"), stop_robot=True)
    rt.watchdog_tick(clock.now() + 10.0)
    rt.stop()
    cmds = out.of("cmd_wheels")[before:]
    assert len(cmds) == 3 and all((c.left, c.right) == (0.0, 0.0) for c, _ in cmds)
    assert all(abs(c.stamp) < 2.0**31 for c, _ in cmds)
    assert rt.snapshot()["counts"]["unencodable_stamps"] == 3


# ----------------------------------------------------------------------------------------------
# Defect 3: non-finite and out-of-bounds fields
# ----------------------------------------------------------------------------------------------

NAN, INF = math.nan, math.inf
V_MAX, W_MAX = SPEC.robot.max_linear_speed, SPEC.robot.max_angular_speed

SCAN_FAULTS = [
    ("angle_min", v) for v in (NAN, INF, -INF, 1.0)
] + [
    ("angle_increment", v) for v in (NAN, INF, -INF, 0.0)
] + [
    ("range_min", v) for v in (NAN, INF, -INF, -0.1, 10.0)
] + [
    ("range_max", v) for v in (NAN, INF, -INF, 0.0, 1e30)
] + [
    ("scan_time", v) for v in (NAN, INF, -INF, -0.1, 1e6)
] + [
    ("time_increment", v) for v in (NAN, INF, -INF, 1.0)
]  # fmt: skip


# The spec's scan layout only: with sensors.adapt (the default) another angle_min is another
# lidar layout, resampled rather than refused (test_sensor_adapt.py); non-finite ones are
# refused on both paths (below).
STRICT = RuntimeConfig(sensors=SensorsConfig(adapt=False))


@pytest.mark.parametrize(("field", "value"), SCAN_FAULTS, ids=[f"{f}={v}" for f, v in SCAN_FAULTS])
def test_every_scan_float_field_is_checked(field: str, value: float) -> None:
    good = Scan.for_spec(1.0, OPEN_ROOM, SPEC)
    assert validate_scan(good, SPEC) == []
    bad = dataclasses.replace(good, **{field: value})
    # Through the wire and the stream, as the runtime receives it (float32 fields).
    configs = [STRICT] + ([RuntimeConfig()] if not math.isfinite(value) else [])
    for cfg in configs:
        stream = Inputs.create(SPEC, cfg, FakeClock()).scan
        stream.offer_bytes(encode(bad))
        assert stream.counts()["invalid"] == 1 and stream.latest() is None, stream.last_problem
        assert field in stream.last_problem


ODOM_FAULTS = [
    (f, v) for f in ("x", "y", "yaw", "vx", "vy", "wz") for v in (NAN, INF, -INF)
] + [
    ("x", 1e6), ("y", -1e300), ("vx", 2 * V_MAX), ("vx", -1e30), ("vy", 2 * V_MAX),
    ("wz", 2 * W_MAX), ("wz", -1e308),
]  # fmt: skip


@pytest.mark.parametrize(("field", "value"), ODOM_FAULTS, ids=[f"{f}={v}" for f, v in ODOM_FAULTS])
def test_every_odometry_field_is_checked(field: str, value: float) -> None:
    good = Odometry(1.0, 2.0, -3.0, 0.5, vx=V_MAX, wz=-W_MAX)
    assert validate_odometry(good, SPEC) == []  # the robot's own top speeds are fine
    if field == "yaw":  # on the wire a yaw is a quaternion: a non-finite one is NaN
        payload = with_yaw_quaternion(good, value)
    else:
        payload = encode(dataclasses.replace(good, **{field: value}))
    stream = Inputs.create(SPEC, RuntimeConfig(), FakeClock()).odom
    stream.offer_bytes(payload)
    assert stream.counts()["invalid"] == 1 and stream.latest() is None, stream.last_problem


def with_yaw_quaternion(odom: Odometry, value: float) -> bytes:
    ros = TYPESTORE.deserialize_cdr(encode(odom), Odometry.ROS_TYPE)
    ros.pose.pose.orientation.z = value
    return bytes(TYPESTORE.serialize_cdr(ros, Odometry.ROS_TYPE, little_endian=True))


GOAL_FAULTS = [("x", NAN), ("y", INF), ("x", -INF), ("yaw", NAN), ("x", 1e6), ("y", -1e300)]


@pytest.mark.parametrize(("field", "value"), GOAL_FAULTS, ids=[f"{f}={v}" for f, v in GOAL_FAULTS])
def test_every_goal_field_is_checked(field: str, value: float) -> None:
    good = GoalPose(1.0, 4.0, -2.0, 0.3)
    assert validate_goal(good, "odom") == []
    if field == "yaw":
        ros = TYPESTORE.deserialize_cdr(encode(good), GoalPose.ROS_TYPE)
        ros.pose.orientation.w = value
        payload = bytes(TYPESTORE.serialize_cdr(ros, GoalPose.ROS_TYPE, little_endian=True))
    else:
        payload = encode(dataclasses.replace(good, **{field: value}))
    stream = Inputs.create(SPEC, RuntimeConfig(), FakeClock()).goal
    stream.offer_bytes(payload)
    assert stream.counts()["invalid"] == 1 and stream.latest() is None, stream.last_problem


def test_odometry_beyond_the_robot_is_refused_not_fed_to_the_ll() -> None:
    # Today's failure: a 1e30 m/s twist reached the LL observation, the network answered NaN
    # and the goal failed through "model errors". Now it is no odometry: the LL never sees it,
    # the watchdog stops the robot, and it drives on when sane odometry returns.
    models = stubs()
    rt, out, clock = navigating_runtime(models=models)
    odom = rt.inputs.odom
    for i in range(30):  # 0.6 s of absurd twist, interleaved with (and then replacing) the good
        t = round(1.001 + 0.02 * i, 6)
        clock.call_at(t, lambda t=t: odom.offer_bytes(encode(Odometry(t, 0, 0, 0, vx=1e30))))
    run_until(rt, clock, 3.0)
    assert odom.counts()["invalid"] == 30
    assert all(np.isfinite(call["obs"]).all() for call in models["ll"].inputs)
    assert np.abs(np.concatenate([c["obs"].ravel() for c in models["ll"].inputs])).max() < 1e3
    snap = rt.snapshot()
    assert snap["counts"]["errors"] == 0 and rt.state() == NavState.NAVIGATING
    assert_commands_never_stopped(out, 0.0, 3.0)

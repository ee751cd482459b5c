"""The runtime at the robot's boundary: what another peer (or a faulty one) on the robot's
network may send, and what the runtime does with it (docs/reliability.md, section 7).

Runtimes here are in-process under a fake clock with stub policies; inputs go through the real
input path (``Stream.offer_bytes``, the TF buffer, the sensor adapter). Publishers are told
apart as the zenoh binding tells them (``rmw_zenoh.sample_source``).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from helpers import stub_models

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs, Stream
from pew_runtime.node.loops import FakeClock, MonotonicClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.sensor_adapt import MAX_PLAN_CELLS, MAX_PLANS, AdaptError, Mount, ScanAdapter
from pew_runtime.node.tf_buffer import (
    MAX_HISTORY,
    MAX_PER_MESSAGE,
    MAX_STATIC_CACHE,
    Pose2D,
    TfBuffer,
)
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.rmw_zenoh import Attachment, sample_source
from pew_runtime.wire.types import (
    Clock,
    DiagnosticLevel,
    GoalPose,
    Image,
    Message,
    Odometry,
    Scan,
    TFMessage,
    Transform,
)

SPEC = DEFAULT_SPEC
PERIOD = SPEC.control.ll_period_s
OPEN_ROOM = np.full(SPEC.lidar.beams, 3.0, dtype=np.float32)
FREE = np.full(SPEC.lidar.beams, SPEC.lidar.range_max, dtype=np.float32)
WALL = np.full(SPEC.lidar.beams, 0.1, dtype=np.float32)  # inside the contact distance
ROBOT = "gid:" + "11" * 16
ATTACKER = "gid:" + "22" * 16
GOAL = GoalPose(0.0, 5.0, 0.0)  # 5 m ahead


class Outputs:
    """Every message through the wire codec, as ``transport.Publisher`` sends it."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock, self.sent = clock, []

    def put(self, topic: str, msg: Message) -> None:
        self.sent.append((topic, decode(type(msg), encode(msg)), self.clock.now()))

    def close(self) -> None:
        pass

    def of(self, topic: str) -> list[tuple[Any, float]]:
        return [(m, t) for name, m, t in self.sent if name == topic]


class WallOutputs(Outputs):
    """:class:`Outputs` stamped with wall-clock arrival (real-time runs)."""

    def __init__(self) -> None:
        super().__init__(MonotonicClock())  # type: ignore[arg-type]
        self._lock = threading.Lock()

    def put(self, topic: str, msg: Message) -> None:
        with self._lock:
            self.sent.append((topic, msg, time.monotonic()))


def runtime(cfg: RuntimeConfig | None = None) -> tuple[Runtime, Outputs, FakeClock]:
    clock = FakeClock()
    cfg = cfg or RuntimeConfig()
    out = Outputs(clock)
    rt = Runtime(stub_models(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    return rt, out, clock


def feed_robot(
    rt: Runtime,
    clock: FakeClock,
    until: float,
    *,
    ranges: Callable[[float], np.ndarray] = lambda t: OPEN_ROOM,
    source: str = ROBOT,
    stamp: Callable[[float], float] = lambda t: t,
    goal: GoalPose | None = GOAL,
) -> None:
    """The robot's own sensors: scans 10 Hz, odometry 50 Hz, images 5 Hz, stamped on its clock
    (``stamp(t)``), and a goal 5 m ahead; PEW and HL ticks at 5 Hz; the LL loop started."""
    s = rt.inputs
    for i in range(round(until / 0.1)):
        t = round(0.043 + 0.1 * i, 6)
        scan = Scan.for_spec(stamp(t), ranges(t), SPEC)
        clock.call_at(t, lambda m=scan: s.scan.offer_bytes(encode(m), source))
    for i in range(round(until / 0.02)):
        t = round(0.02 * i, 6)
        odom = encode(Odometry(stamp(t), 0.0, 0.0, 0.0))
        clock.call_at(t, lambda m=odom: s.odom.offer_bytes(m, source))
        if i % 10 == 0:
            image = encode(Image(stamp(t), np.zeros((128, 128, 3), np.uint8)))
            clock.call_at(t, lambda m=image: s.image.offer_bytes(m, source))
    if goal is not None:
        clock.call_at(0.0, lambda: s.goal.offer_bytes(encode(goal)))
    for i in range(round(until / 0.2)):
        clock.call_at(0.01 + 0.2 * i, lambda: rt.faults.run("pew", rt.pew_tick, clock.now(), False))
        clock.call_at(0.015 + 0.2 * i, lambda: rt.faults.run("hl", rt.hl_tick, clock.now(), True))
    rt.ll_loop.start(at=0.0)


def run_until(rt: Runtime, clock: FakeClock, t: float) -> None:
    while clock.now() < t:
        assert rt.ll_iteration()


def moving(cmd: Any) -> bool:
    return cmd.left != 0.0 or cmd.right != 0.0


# ----------------------------------------------------------------------------------------------
# Time lines: per publisher, against the runtime's clock
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "robot, attacker", [(ROBOT, ATTACKER), ("", "")], ids=["two-gids", "anonymous"]
)
def test_scans_stamped_an_hour_ahead_by_another_peer_never_hide_the_wall(
    robot: str, attacker: str
) -> None:
    """Another peer publishes free-space scans stamped one hour ahead at 2.5 Hz while the
    robot's own lidar sees a wall from 1.0 s on: every one of the robot's scans is taken, every
    attacker scan refused as off its time line, and the robot stops at the wall at once."""
    rt, out, clock = runtime()
    feed_robot(rt, clock, 3.0, source=robot, ranges=lambda t: WALL if t >= 1.0 else OPEN_ROOM)
    attacks = [round(0.3 + 0.4 * i, 6) for i in range(7)]
    for t in attacks:
        fake = encode(Scan.for_spec(t + 3600.0, FREE, SPEC))
        clock.call_at(t, lambda m=fake: rt.inputs.scan.offer_bytes(m, attacker))
    run_until(rt, clock, 3.0)
    counts = rt.inputs.scan.counts()
    assert counts["off_time_line"] == len(attacks)
    assert counts["out_of_order"] == 0
    assert counts["valid"] == 30  # every scan of the robot's own
    assert rt.state() == NavState.FAILED and "contact" in rt.nav.reason
    after_wall = [(c, t) for c, t in out.of("cmd_wheels") if t >= 1.043 + PERIOD]
    assert after_wall and not any(moving(c) for c, _ in after_wall)
    assert any(moving(c) for c, t in out.of("cmd_wheels") if t < 1.0)  # it did drive before
    assert "off its time line" in rt.inputs.scan.last_problem


def test_one_publisher_stamping_ahead_never_refuses_another_publishers_scans() -> None:
    """Order is kept per publisher: a peer whose stamps run 1 s ahead (within the window) makes
    none of the robot's own scans "out of order"."""
    clock = FakeClock()
    inputs = Inputs.create(SPEC, RuntimeConfig(), clock)
    for _ in range(20):
        clock.advance(0.1)
        t = clock.now()
        inputs.scan.offer_bytes(encode(Scan.for_spec(t, OPEN_ROOM, SPEC)), ROBOT)
        inputs.scan.offer_bytes(encode(Scan.for_spec(t + 1.0, OPEN_ROOM, SPEC)), ATTACKER)
    counts = inputs.scan.counts()
    assert counts["valid"] == 40 and counts["invalid"] == 0, inputs.scan.last_problem


def test_a_stamp_far_off_the_line_is_refused_and_never_refuses_later_sane_data() -> None:
    clock = FakeClock()
    stream = Inputs.create(SPEC, RuntimeConfig(), clock).odom
    refused = []
    for i in range(30):
        clock.advance(0.02)
        t = clock.now()
        stamp = t + 3600.0 if i == 10 else t  # one wild stamp from the robot's own driver
        stream.offer_bytes(encode(Odometry(stamp, 0.0, 0.0, 0.0)))
        if stream.counts()["invalid"] > len(refused):
            refused.append(i)
    assert refused == [10]
    assert stream.counts()["off_time_line"] == 1 and stream.counts()["time_lines"] == 0


def test_a_restarted_source_starts_a_new_time_line_after_the_window() -> None:
    """A bridge restarted stamps from 0 again: refused while the old line's publisher is
    fresh, taken as a new time line once it has been quiet for the topic's timeout."""
    clock = FakeClock(start=100.0)
    stream: Stream[Odometry] = Inputs.create(SPEC, RuntimeConfig(), clock).odom
    stream.offer_bytes(encode(Odometry(500.0, 0.0, 0.0, 0.0)))
    clock.advance(0.1)
    stream.offer_bytes(encode(Odometry(0.0, 0.0, 0.0, 0.0)))
    assert stream.counts()["off_time_line"] == 1
    clock.advance(0.6)  # past the 0.5 s odometry timeout
    stream.offer_bytes(encode(Odometry(0.6, 0.0, 0.0, 0.0)))
    assert stream.counts()["valid"] == 2 and stream.counts()["time_lines"] == 1
    assert stream.line_start_order == stream.latest().order


def test_a_publisher_is_told_by_its_rmw_zenoh_gid() -> None:
    gid = bytes(range(16))
    assert sample_source(Attachment(gid)()) == "gid:" + gid.hex()
    assert sample_source(b"short") == ""  # a malformed attachment is no GID, not an error
    assert sample_source(None) == ""


def test_the_stamp_window_is_not_applied_in_lockstep() -> None:
    """Lockstep stamps are the simulator's time, which runs at its own pace against ours."""
    clock = FakeClock()
    cfg = RuntimeConfig.from_dict({"sim": {"enabled": True}})
    stream = Inputs.create(SPEC, cfg, clock).odom
    for i in range(10):
        stream.offer_bytes(encode(Odometry(10.0 * i, 0.0, 0.0, 0.0)))
    assert stream.counts()["valid"] == 10


# ----------------------------------------------------------------------------------------------
# TF: bounded per frame by count as well as by span; static means static
# ----------------------------------------------------------------------------------------------


def flood_message(stamp: float | Callable[[int], float], n: int = 500) -> list[Transform]:
    """One ``tf`` message of ``n`` transforms of ``map -> odom``."""
    at = stamp if callable(stamp) else (lambda i: stamp)
    return [Transform(at(i), "map", "odom", x=0.001 * i) for i in range(n)]


def test_a_tf_flood_with_one_repeated_stamp_keeps_memory_flat() -> None:
    """500 transforms per message, all one stamp, 200 messages: the buffer keeps one of them
    and the heap holds no more objects than before (a buffer that keeps every one holds tens
    of thousands, and a full garbage collection over them stalls the control loop)."""
    buf = TfBuffer(10.0)
    buf.add(flood_message(1.0), static=False)
    gc.collect()
    before = len(gc.get_objects())
    for _ in range(200):
        buf.add(flood_message(1.0), static=False)
    gc.collect()
    assert buf.counts()["transforms"] == 1
    assert len(gc.get_objects()) - before < 1_000
    # The newest word stands: the last transform read of the last message.
    assert buf.lookup("map", "odom") == Pose2D(0.001 * (MAX_PER_MESSAGE - 1), 0.0, 0.0)


def test_a_tf_flood_of_distinct_stamps_is_bounded_per_frame_by_count() -> None:
    buf = TfBuffer(60.0)
    for k in range(100):  # stamps 0.1 ms apart: all inside the 60 s span
        buf.add(flood_message(lambda i, k=k: 1e-4 * (500 * k + i)), static=False)
    assert buf.counts()["transforms"] == MAX_HISTORY
    pose = buf.lookup("map", "odom", stamp=4.97505)  # interpolated inside what is kept
    assert pose is not None and abs(pose.x - 0.2505) < 1e-6


def test_one_tf_message_is_read_up_to_a_bound() -> None:
    buf = TfBuffer()
    many = [Transform(1.0, "base_link", f"f{i}", x=1.0) for i in range(MAX_PER_MESSAGE + 50)]
    buf.add(many, static=False)
    assert buf.counts()["frames"] == MAX_PER_MESSAGE
    assert buf.counts()["invalid"] == 1 and "transforms in one message" in buf.last_problem


@pytest.mark.slow
def test_the_control_loop_keeps_its_rate_under_a_tf_flood() -> None:
    """Real time: 500 transforms per message at 50 Hz for 10 s beside healthy sensors; no gap
    between two wheel commands exceeds the stall bound and the buffer stays at its bound."""
    cfg = RuntimeConfig()
    clock = MonotonicClock()
    out = WallOutputs()
    rt = Runtime(stub_models(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    stop = threading.Event()
    tf_buf = rt.inputs.tf
    assert tf_buf is not None

    def sensors() -> None:
        k, t0 = 0, time.monotonic()
        while not stop.wait(max(0.0, t0 + 0.02 * k - time.monotonic())):
            t = time.monotonic()
            rt.inputs.odom.offer_bytes(encode(Odometry(t, 0.0, 0.0, 0.0)))
            if k % 5 == 0:
                rt.inputs.scan.offer_bytes(encode(Scan.for_spec(t, OPEN_ROOM, SPEC)))
            payload = encode(TFMessage(flood_message(t)))
            tf_buf.offer_bytes(payload, static=False)
            k += 1

    feeder = threading.Thread(target=sensors, daemon=True)
    feeder.start()
    with rt:
        time.sleep(10.0)
    stop.set()
    feeder.join(2.0)
    times = [t for topic, _, t in out.sent if topic == "cmd_wheels"]
    assert max(np.diff(times)) <= cfg.watchdog.stall_timeout_s
    assert tf_buf.counts()["transforms"] <= MAX_HISTORY


def test_a_latched_lidar_mount_is_never_changed_by_another_peer() -> None:
    """The first tf_static mount stands: a flipped one (static, or sent on tf as if it moved)
    is refused, counted and reported as an error in diagnostics; the same one again is fine."""
    rt, _, _ = runtime()
    tf_buf = rt.inputs.tf
    assert tf_buf is not None
    mount = Transform(0.0, "base_link", "laser", x=0.1)
    tf_buf.offer_bytes(encode(TFMessage([mount])), static=True)
    tf_buf.offer_bytes(encode(TFMessage([mount])), static=True)  # re-sent: the same mount
    flipped = Transform(0.0, "base_link", "laser", x=0.1, yaw=math.pi)
    tf_buf.offer_bytes(encode(TFMessage([flipped])), static=True)
    tf_buf.offer_bytes(encode(TFMessage([Transform(1.0, "odom", "laser")])), static=False)
    assert tf_buf.static_pose("base_link", "laser") == Pose2D(0.1, 0.0, 0.0)
    assert tf_buf.counts()["static_refused"] == 2
    assert "latched" in tf_buf.last_problem
    inputs_status = {s.name: s for s in rt.diagnostics_message().status}["pew_runtime: inputs"]
    assert inputs_status.level == DiagnosticLevel.ERROR
    assert "tf_static" in inputs_status.message


def test_the_static_pose_cache_is_bounded_whatever_frames_scans_name() -> None:
    buf = TfBuffer()
    buf.add([Transform(0.0, "base_link", "laser", x=0.1)], static=True)
    for i in range(5_000):
        assert buf.static_pose("base_link", f"frame{i}") is None
    assert buf.counts()["static_cache"] <= MAX_STATIC_CACHE
    adapter = ScanAdapter(SPEC.lidar, Mount(), lambda frame: None)
    with pytest.raises(AdaptError, match="frame_id of 4000000 characters"):
        adapter.mount_for("x" * 4_000_000)
    buf.add([Transform(0.0, "base_link", "y" * 4_000_000)], static=True)
    assert buf.counts()["frames"] == 1 and len(buf.last_problem) < 300
    assert buf.static_pose("base_link", "laser") == Pose2D(0.1, 0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# The scan adapter: the work one message may cost, and caches keyed by wire data
# ----------------------------------------------------------------------------------------------


def test_a_huge_scan_in_a_tiny_arc_with_a_new_layout_each_time_is_refused_cheaply() -> None:
    """100,000 beams in a 0.01 rad arc, a new angle_min every message: each is refused with the
    plan's cost in the reason, before any plan is built (the old adapter built a dense
    100,000 x 360 matrix per message: seconds and hundreds of MB each)."""
    adapter = ScanAdapter(SPEC.lidar, Mount())
    n = 100_000
    ranges = np.full(n, 2.0, np.float32)
    start = time.perf_counter()
    for i in range(20):
        scan = Scan(stamp=float(i), ranges=ranges, angle_min=-1.0 + 0.01 * i,
                    angle_increment=0.01 / n, range_min=0.05, range_max=10.0)  # fmt: skip
        with pytest.raises(AdaptError, match="resampling plan of 100000 x 360"):
            adapter(scan)
    assert time.perf_counter() - start < 1.0  # 20 refusals; building one plan took seconds
    assert adapter.cached_plans == 0  # nothing was built


def test_plans_are_cached_by_layout_in_a_bounded_lru() -> None:
    """A driver changing layout every scan keeps at most MAX_PLANS plans; the layout in use
    stays cached however many others pass through."""
    adapter = ScanAdapter(SPEC.lidar, Mount())
    main = Scan(stamp=0.0, ranges=np.full(720, 2.0, np.float32), angle_min=-math.pi,
                angle_increment=2 * math.pi / 720, range_min=0.05, range_max=10.0)  # fmt: skip
    out = adapter(main)
    for i in range(100):
        odd = dataclasses.replace(main, angle_min=-math.pi + 1e-3 * (i + 1))
        adapter(odd)
        adapter(main)  # used again: never the least recent
    assert adapter.cached_plans == MAX_PLANS
    np.testing.assert_allclose(adapter(main).ranges, out.ranges)


def test_a_cost_bounded_scan_of_a_dense_lidar_is_still_adapted() -> None:
    """Within the bound (an 11,000-beam full turn) the plan is built and the scan resampled."""
    n = MAX_PLAN_CELLS // SPEC.lidar.beams
    scan = Scan(stamp=0.0, ranges=np.full(n, 2.0, np.float32), angle_min=-math.pi,
                angle_increment=2 * math.pi / n, range_min=0.05, range_max=10.0)  # fmt: skip
    out = ScanAdapter(SPEC.lidar, Mount())(scan)
    assert len(out.ranges) == SPEC.lidar.beams and np.allclose(out.ranges, 2.0)


# ----------------------------------------------------------------------------------------------
# Time line resets drop the goal: lockstep clock back, odometry restarted, odometry backwards
# ----------------------------------------------------------------------------------------------


def lockstep_runtime() -> tuple[Runtime, Outputs, FakeClock]:
    return runtime(RuntimeConfig.from_dict({"sim": {"enabled": True}}))


def lockstep_step(rt: Runtime, t: float, ranges: np.ndarray = OPEN_ROOM) -> Any:
    s = rt.inputs
    t = round(t, 6)
    s.clock.offer(Clock(t))
    s.odom.offer(Odometry(t, 0.0, 0.0, 0.0))
    s.image.offer(Image(t, np.zeros((128, 128, 3), np.uint8)))
    s.scan.offer(Scan.for_spec(t, ranges, SPEC))
    assert rt.sim_step(wait_s=0.0)
    return rt.outputs.of("cmd_wheels")[-1][0]  # type: ignore[attr-defined]


def test_a_sim_clock_jumping_back_starts_a_new_time_line_and_drops_the_goal() -> None:
    """A simulator reset puts its clock back 50 s while every scan shows contact: no command
    after the jump moves the robot, the goal is dropped (not driven on), nothing of the old
    line counts as fresh, and a new goal on the new line drives again."""
    rt, _, _ = lockstep_runtime()
    rt.inputs.goal.offer(GoalPose(50.0, 4.0, 0.0))
    driven = [moving(lockstep_step(rt, 50.0 + 0.1 * i)) for i in range(10)]
    assert any(driven) and rt.state() == NavState.NAVIGATING
    after = [moving(lockstep_step(rt, 0.1 * i, WALL)) for i in range(40)]
    assert not any(after)
    assert rt.state() == NavState.IDLE and "went back" in rt.nav.reason
    assert rt.counts["time_line_resets"] == 1 and rt.nav.goal is None
    # The old goal (stamped 50 s on the old line) is not taken again when sim time passes it.
    rt.inputs.goal.offer(GoalPose(4.0, 4.0, 0.0))
    cmds = [moving(lockstep_step(rt, 4.0 + 0.1 * i)) for i in range(10)]
    assert any(cmds) and rt.state() == NavState.NAVIGATING


def test_a_restarted_odometry_source_drops_the_goal_and_waits_for_a_new_one() -> None:
    """Real time: the odometry's source restarts (a bridge restarted, stamps from 0 after 1.5 s
    of silence) with no new episode: the robot stops, diagnostics say why, and it waits."""
    rt, out, clock = runtime()
    feed_robot(rt, clock, 1.5, stamp=lambda t: 1000.0 + t)
    s = rt.inputs
    for i in range(100):  # the restarted source, stamps from 0, from 2.0 s on
        t = round(2.0 + 0.02 * i, 6)
        odom = encode(Odometry(0.02 * i, 0.0, 0.0, 0.0))
        clock.call_at(t, lambda m=odom: s.odom.offer_bytes(m, ROBOT))
        if i % 5 == 0:
            scan = encode(Scan.for_spec(0.02 * i, OPEN_ROOM, SPEC))
            clock.call_at(t + 0.003, lambda m=scan: s.scan.offer_bytes(m, ROBOT))
    run_until(rt, clock, 1.4)
    assert rt.state() == NavState.NAVIGATING
    run_until(rt, clock, 4.0)
    assert s.odom.counts()["time_lines"] == 1
    assert rt.state() == NavState.IDLE and "new time line" in rt.nav.reason
    assert not any(moving(c) for c, t in out.of("cmd_wheels") if t >= 2.0)
    nav = {x.name: x for x in rt.diagnostics_message().status}["pew_runtime: navigation"]
    assert "new time line" in nav.message and rt.counts["goals_dropped"] == 1


def test_odometry_stamps_running_backwards_stop_the_robot() -> None:
    """Odometry whose stamps run backwards in small steps: refused as out of order, the robot
    stops at the watchdog timeout, and the restarted line drops the goal: stop, not drive."""
    rt, out, clock = runtime()
    feed_robot(rt, clock, 4.0, stamp=lambda t: t if t < 1.0 else 2.0 - t)
    run_until(rt, clock, 4.0)
    late = [moving(c) for c, t in out.of("cmd_wheels") if t >= 1.0 + 0.5 + PERIOD]
    assert late and not any(late)
    assert rt.state() == NavState.IDLE and rt.counts["goals_dropped"] >= 1


# ----------------------------------------------------------------------------------------------
# Goals that cannot be brought to odom; strings from the wire; last_error
# ----------------------------------------------------------------------------------------------


def test_a_goal_with_no_transform_yet_stops_the_robot_instead_of_the_old_goal() -> None:
    rt, out, clock = runtime()
    feed_robot(rt, clock, 3.0)
    clock.call_at(
        1.0, lambda: rt.inputs.goal.offer_bytes(encode(GoalPose(1.0, 2.0, 0.0, frame_id="map")))
    )
    run_until(rt, clock, 0.9)
    assert rt.state() == NavState.NAVIGATING
    run_until(rt, clock, 2.0)
    assert rt.state() == NavState.IDLE and "waiting for tf" in rt.nav.reason
    assert not any(moving(c) for c, t in out.of("cmd_wheels") if t > 1.0 + PERIOD)
    # Once map -> odom appears the waiting goal is taken.
    tf_buf = rt.inputs.tf
    assert tf_buf is not None
    tf_buf.add([Transform(2.0, "map", "odom")], static=False)
    run_until(rt, clock, 2.5)
    assert rt.state() == NavState.NAVIGATING and rt.goals.frame == "map"


def test_a_goal_with_a_huge_frame_id_keeps_diagnostics_small() -> None:
    """One goal with a 4 MB frame_id: refused by its size before it is decoded (never held as
    the stream's last message), and no diagnostics message grows with it."""
    rt, _, clock = runtime()
    feed_robot(rt, clock, 1.0, goal=None)
    clock.call_at(
        0.5,
        lambda: rt.inputs.goal.offer_bytes(
            encode(GoalPose(0.5, 2.0, 0.0, frame_id="x" * 4_000_000))
        ),
    )
    run_until(rt, clock, 1.0)
    assert rt.inputs.goal.counts()["undecodable"] == 1
    assert rt.inputs.goal.last_decoded is None
    assert "too large" in rt.inputs.goal.last_problem
    size = len(encode(rt.diagnostics_message()))
    assert size < 20_000, size


def test_the_ll_prewarm_never_writes_junk_into_last_error() -> None:
    """Junk after a valid scan: the pre-warm decodes the newest valid scan, not the junk, and a
    real error stays in last_error."""
    rt, _, clock = runtime()
    feed_robot(rt, clock, 1.0)
    run_until(rt, clock, 1.0)
    rt.faults.fault("ll", ValueError("a real one"), stop_robot=False)
    for _ in range(20):
        rt.inputs.scan.offer_bytes(b"\x00\x01\x00\x00junk")
        rt.ll_prewarm()
    assert rt.last_error == "ll: ValueError: a real one"
    assert rt.counts["prewarm_errors"] == 0

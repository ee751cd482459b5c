"""Reliability suite, part 2: faults injected into a running runtime, and what the robot does.

* In-process (the :class:`~pew_runtime.node.Runtime` with its real threads, over loopback
  zenoh, fed by ``test_runtime.FakeRobot``, deterministic stub policies so every assertion is
  about the runtime and not about what a network happens to output): scans stop and resume,
  arrive out of order or duplicated, the camera stops, the odometry jumps.
* Between processes (``pew-nav sim`` and ``pew-nav run`` with the shipped models): the bridge is
  SIGKILLed mid-episode and restarted, and the runtime is SIGKILLed under a driving robot.

Measured delays go to the file named by ``PEW_RELIABILITY_REPORT`` (JSON lines) when it is set;
docs/reliability.md quotes them. Every zenoh session obeys the network rule (multicast off,
127.0.0.1 only) on a free port, never 7447; every child process is killed in ``finally``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from helpers import (
    MODELS,
    OPEN_ROOM,
    SPEC,
    WORLD,
    FakeRobot,
    MemoryOutputs,
    Recorder,
    nonzero,
    recorder,
    runtime_config,
    spawn_bridge,
    spawn_runtime,
    stub_models,
    wait_until,
)

from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    peer_connect,
    zenoh_config,
)
from pew_runtime.wire.types import Diagnostics, Odometry, Scan, WheelCommand
from sim_bridge.stack.launch import Launcher

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parent.parent
PERIOD = SPEC.control.ll_period_s
TIMEOUT = RuntimeConfig().watchdog.scan_timeout_s
# Scheduling noise allowed on top of "threshold + one control period" on this 2-core machine
# with a training job on the other core (the runtime's own figure is 0.52-0.56 s).
SLACK_S = 0.2


def report(name: str, **figures: Any) -> None:
    path = os.environ.get("PEW_RELIABILITY_REPORT")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"test": name, **figures}) + "\n")


# ----------------------------------------------------------------------------------------------
# In-process runtime over loopback zenoh
# ----------------------------------------------------------------------------------------------


@pytest.fixture()
def hub(port: int) -> Iterator[zenoh.Session]:
    """The test's session in the bridge role: the runtime connects to it."""
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert check_network_rule(conf) == []
    with open_session(conf) as session:
        yield session


@pytest.fixture()
def live(hub: zenoh.Session, port: int) -> Iterator[tuple[Runtime, FakeRobot, Recorder]]:
    """A started runtime (stub policies: the grid centre 1 m ahead, 3 rad/s on both wheels)
    driving a fake robot towards a goal 4 m ahead."""
    ns = f"f{port}"
    cfg = runtime_config(port, ns)
    conf = zenoh_config(listen=cfg.zenoh.listen, connect=cfg.zenoh.connect)
    assert check_network_rule(conf) == []
    rec = recorder(hub, ns)
    with open_session(conf) as session:
        rt = zenoh_runtime(session, stub_models(), SPEC, cfg)
        with FakeRobot(hub, ns) as robot, rt:
            assert wait_until(lambda: rt.inputs.odom.valid and rec["cmd_wheels"], 10)
            robot.goal(4.0, 0.0)
            assert wait_until(lambda: any(nonzero(c) for _, c in rec["cmd_wheels"]), 10)
            yield rt, robot, rec
    assert rt.stopped


def commands_since(rec: Recorder, t: float) -> list[tuple[float, WheelCommand]]:
    return [(when, c) for when, c in rec["cmd_wheels"] if when > t]


def test_scans_stop_zero_within_threshold_then_resume_without_restart(
    live: tuple[Runtime, FakeRobot, Recorder],
) -> None:
    rt, robot, rec = live
    # Counted from here: on a loaded machine a scan may already have come late once while the
    # robot got going, which is a stale stop of its own.
    stops_before = rt.snapshot()["counts"]["stale_stops"]
    robot.scans = False
    robot.wait_ticks(1)  # a scan being published right now still counts as the last one
    last_scan = robot.scan_times[-1][1]
    assert wait_until(lambda: rt.state() == NavState.STALE, 3)
    # The zero command reaches the recorder over zenoh a little after the state changes.
    assert wait_until(lambda: any(not nonzero(c) for _, c in commands_since(rec, last_scan)), 1)
    first_zero = next(t for t, c in commands_since(rec, last_scan) if not nonzero(c))
    delay = first_zero - last_scan
    assert TIMEOUT < delay <= TIMEOUT + PERIOD + SLACK_S
    # Stays stopped, still commanding.
    assert wait_until(lambda: len(commands_since(rec, first_zero)) >= 8, 5)
    assert not any(nonzero(c) for _, c in commands_since(rec, first_zero))
    assert rt.snapshot()["counts"]["stale_stops"] == stops_before + 1  # this outage: one stop

    resumed = time.monotonic()
    robot.scans = True
    assert wait_until(lambda: any(nonzero(c) for _, c in commands_since(rec, resumed)), 3)
    first_move = next(t for t, c in commands_since(rec, resumed) if nonzero(c))
    assert rt.state() == NavState.NAVIGATING and rt.alive
    assert rt.snapshot()["counts"]["errors"] == 0
    report(
        "scans_stop", zero_after_s=round(delay, 3), resume_after_s=round(first_move - resumed, 3)
    )


def test_reordered_and_duplicated_scans_are_counted_and_never_used(
    hub: zenoh.Session, live: tuple[Runtime, FakeRobot, Recorder]
) -> None:
    rt, robot, rec = live
    # Blocking congestion control: these must all arrive, so the count can be exact.
    block = zenoh.CongestionControl.BLOCK
    inject = Publisher(hub, keys(rt.config.namespace).scan, congestion_control=block)
    wall = np.full(SPEC.lidar.beams, 0.1, np.float32)  # an obstacle inside the robot: contact
    before = rt.inputs.scan.counts()
    old_stamps = set()
    n_old, n_dup = 6, 6

    def counted(n: int) -> bool:  # the first n injected scans, and nothing else
        return rt.inputs.scan.counts()["out_of_order"] == before["out_of_order"] + n

    assert wait_until(lambda: robot.scan_times[-1][0] > 1.0, 3)
    for i in range(n_old):
        newest = robot.scan_times[-1][0]
        # Older than scans the runtime already has, and off the robot's 0.1 s grid, so a
        # command answering one of them could only have used the injected scan.
        old = round(newest - 0.25 - 0.001 * (i + 1), 6)
        old_stamps.add(old)
        inject.put(Scan.for_spec(old, wall, SPEC))
        assert wait_until(lambda n=i + 1: counted(n), 3)
    newest = robot.scan_times[-1][0]
    for i in range(n_dup):
        # each a second copy of another scan the robot sent
        assert wait_until(lambda last=newest: robot.scan_times[-1][0] > last, 3)
        robot.wait_ticks(1)  # ... and published
        newest = robot.scan_times[-1][0]
        inject.put(Scan.for_spec(newest, OPEN_ROOM, SPEC))
        assert wait_until(lambda n=n_old + i + 1: counted(n), 3)
    expected = before["out_of_order"] + n_old + n_dup
    # Three more of the robot's scans commanded on: none of them counted as out of order.
    assert wait_until(lambda: max(c.stamp for _, c in rec["cmd_wheels"]) >= newest + 0.3, 3)
    after = rt.inputs.scan.counts()
    assert after["out_of_order"] == expected  # exactly one per injected scan, nothing else
    assert after["invalid"] - before["invalid"] == n_old + n_dup
    # Not used: the contact they carry never happened, and no command answers their stamps.
    assert rt.state() == NavState.NAVIGATING
    assert not old_stamps & {c.stamp for _, c in rec["cmd_wheels"]}
    assert any(nonzero(c) for _, c in rec["cmd_wheels"][-3:])
    assert "out of order" in rt.inputs.scan.last_problem or "duplicate" in (
        rt.inputs.scan.last_problem
    )
    diag_keys = rt.diagnostics_message().status[-1].values
    assert int(diag_keys["scan_out_of_order"]) == expected
    inject.close()


def test_camera_stops_ll_finishes_its_subgoal_then_waits_for_pew(
    live: tuple[Runtime, FakeRobot, Recorder],
) -> None:
    rt, robot, rec = live
    put = robot.put
    camera = {"on": True}
    robot.put = lambda name, msg: None if name == "image" and not camera["on"] else put(name, msg)
    camera["on"] = False
    off = time.monotonic()
    time.sleep(2.0)  # real time measured: twice image_timeout_s with no image
    pew_times = [t for t, _ in rec["pew_values"]]
    last_pew = max(pew_times)
    # PEW runs only when the HL decides (navigation.decisions = "subgoal-end"), and never on an
    # image older than image_timeout_s (1 s): none after that, decision or not.
    cfg = rt.config
    assert last_pew - off <= cfg.watchdog.image_timeout_s + SLACK_S
    snap = rt.snapshot()
    # The LL keeps driving towards the subgoal the HL chose with the last PEW values.
    assert all(nonzero(c) for _, c in commands_since(rec, off + 0.1))
    assert rt.state() == NavState.NAVIGATING
    decisions = snap["navigation"]["decisions"]

    # At the subgoal (teleported onto it), the HL needs fresh PEW values to choose the next
    # one: without a camera it waits, and the robot waits with it, stopped.
    sg = rt.nav.subgoal
    assert sg is not None
    robot.pose = np.array([sg.xy[0], sg.xy[1], robot.pose[2]])
    reached = time.monotonic()
    assert wait_until(lambda: rt.snapshot()["counts"]["hl_waiting_for_pew"] > 0, 2)
    assert wait_until(lambda: not nonzero(rec["cmd_wheels"][-1][1]), 1)
    first_zero = next(t for t, c in commands_since(rec, reached) if not nonzero(c))
    skipped = rt.snapshot()["counts"]["pew_skipped"]
    # each tick tries, on a stale image
    assert wait_until(lambda: rt.snapshot()["counts"]["pew_skipped"] >= skipped + 3, 3)
    assert not any(nonzero(c) for _, c in commands_since(rec, first_zero))
    assert rt.snapshot()["navigation"]["decisions"] == decisions  # no decision without PEW

    camera["on"] = True
    back = time.monotonic()
    assert wait_until(lambda: any(nonzero(c) for _, c in commands_since(rec, back)), 3)
    moving = next(t for t, c in commands_since(rec, back) if nonzero(c))
    assert rt.snapshot()["navigation"]["decisions"] > decisions
    assert rt.snapshot()["counts"]["errors"] == 0
    report(
        "camera_stops",
        pew_stopped_after_s=round(last_pew - off, 3),
        stop_at_subgoal_after_s=round(first_zero - reached, 3),
        drives_again_after_s=round(moving - back, 3),
    )


def test_odometry_jump_replans_from_the_new_pose(
    live: tuple[Runtime, FakeRobot, Recorder],
) -> None:
    rt, robot, rec = live
    assert wait_until(lambda: rt.nav.subgoal is not None, 2)
    decisions = rt.snapshot()["navigation"]["decisions"]
    # Teleport 5 m sideways (an odometry reset, a relocalisation): the subgoal the HL chose is
    # now far away. It is abandoned and the HL re-plans from where the robot now is.
    jumped = time.monotonic()
    robot.pose = robot.pose + np.array([0.0, 5.0, 0.0])
    assert wait_until(lambda: rt.snapshot()["navigation"]["abandoned"] == 1, 2)
    assert wait_until(lambda: rt.snapshot()["navigation"]["decisions"] > decisions, 2)
    replanned = time.monotonic() - jumped

    def near_new_pose() -> bool:
        sub = rec["subgoal"][-1][1]
        return math.hypot(sub.x - robot.pose[0], sub.y - robot.pose[1]) < 2.0

    assert wait_until(near_new_pose, 2)  # the new subgoal was chosen from the new pose
    assert rt.state() == NavState.NAVIGATING and rt.snapshot()["counts"]["errors"] == 0
    # Jumping onto the goal ends the goal: arrived, wheels zero within a control period.
    robot.pose = np.array([4.0, 0.0, 0.0])
    at_goal = time.monotonic()
    assert wait_until(lambda: rt.state() == NavState.ARRIVED, 2)
    assert wait_until(lambda: not nonzero(rec["cmd_wheels"][-1][1]), 1)
    stop = next(t for t, c in commands_since(rec, at_goal) if not nonzero(c)) - at_goal
    assert stop <= 2 * PERIOD + SLACK_S
    report("odometry_jump", replanned_after_s=round(replanned, 3), arrived_stop_s=round(stop, 3))


def test_a_too_close_return_is_contact_not_free_space() -> None:
    # REP 117: -inf is "detection too close to quantify". It used to read as range_max (free);
    # it is range_min now, so the contact check stops the robot.
    clock = FakeClock()
    cfg = RuntimeConfig()
    out = MemoryOutputs(clock)
    rt = Runtime(stub_models(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    from pew_runtime.wire.types import GoalPose, Image

    rt.inputs.goal.offer(GoalPose(0.0, 4.0, 0.0))
    ranges = OPEN_ROOM.copy()
    ranges[0] = -np.inf
    rt.inputs.odom.offer(Odometry(0.0, 0.0, 0.0, 0.0))
    rt.inputs.image.offer(Image(0.0, np.zeros((128, 128, 3), np.uint8)))
    rt.inputs.scan.offer(Scan.for_spec(0.0, ranges, SPEC))
    rt.pew_tick(0.0)
    rt.hl_tick(0.0)
    rt.ll_tick(0.0)
    assert rt.state() == NavState.FAILED and "contact" in rt.snapshot()["navigation"]["reason"]
    assert not nonzero(out.of("cmd_wheels")[-1][0])


# ----------------------------------------------------------------------------------------------
# Bridge and runtime as processes (pew-nav sim, pew-nav run with the shipped models)
# ----------------------------------------------------------------------------------------------

needs_stack = pytest.mark.skipif(
    not (MODELS / "manifest.json").exists(), reason="no shipped models"
)


class Listener:
    """The test's own peer: commands, scans and the runtime's diagnostics, with arrival times."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        k = keys(ns)
        topics = {
            "cmd_wheels": (k.cmd_wheels, WheelCommand),
            "scan": (k.scan, Scan),
            "odom": (k.odom, Odometry),
            "diagnostics": (k.diagnostics, Diagnostics),
        }
        self.rec = Recorder(session, topics)

    def __getitem__(self, name: str) -> list[tuple[float, Any]]:
        return self.rec[name]

    def runtime_state(self) -> str | None:
        for _, diag in reversed(self.rec["diagnostics"]):
            for s in diag.status:
                if s.name == "pew_runtime: navigation":
                    return s.values["state"]
        return None


def start_episode(session: zenoh.Session, ns: str, listen: Listener, goal_from: str) -> Any:
    from sim_bridge.bridge import protocol as ep

    # A short task: the point is a robot the runtime drives, not where it gets to.
    reply = ep.reset_episode(session, ep.ResetRequest(band=(1.5, 3.0), seed=3), ns)
    t = time.monotonic()
    assert wait_until(lambda: any(nonzero(c) for _, c in commands_since(listen.rec, t)), 20), (
        f"the runtime never drove after the {goal_from} reset"
    )
    return reply


@needs_stack
def test_bridge_killed_mid_episode_runtime_stops_then_recovers_without_restart() -> None:
    pytest.importorskip("pybullet")
    port = free_loopback_port()
    ns = f"k{port}"
    conf = zenoh_config(connect=peer_connect(port))
    assert check_network_rule(conf) == []
    with Launcher() as launcher, open_session(conf) as session:
        bridge = spawn_bridge(launcher, port, ns)
        runtime = spawn_runtime(launcher, port, ns)
        listen = Listener(session, ns)
        launcher.wait_for(lambda: listen["cmd_wheels"] and listen["scan"], "stack not up", 60)
        start_episode(session, ns, listen, "first")

        launcher.kill(bridge)  # SIGKILL: no goodbye, sensors just stop
        last_scan = listen["scan"][-1][0]
        assert wait_until(lambda: listen.runtime_state() == "stopped-stale", 5)
        assert wait_until(
            lambda: any(not nonzero(c) for _, c in commands_since(listen.rec, last_scan)), 1
        )
        after = commands_since(listen.rec, last_scan)
        first_zero = next(t for t, c in after if not nonzero(c))
        delay = first_zero - last_scan
        assert delay <= TIMEOUT + PERIOD + SLACK_S
        # Stays stopped, still commanding.
        assert wait_until(lambda: len(commands_since(listen.rec, first_zero)) >= 8, 5)
        assert not any(nonzero(c) for _, c in commands_since(listen.rec, first_zero))
        assert runtime.running()

        # The same port again: the runtime's session reconnects by itself, the new bridge's
        # stamps start again from 0 (a new time line), and a new episode is driven.
        down = time.monotonic()
        bridge = spawn_bridge(launcher, port, ns)
        new_scans = lambda: [s for t, s in listen["scan"] if t > down]  # noqa: E731
        assert wait_until(lambda: bool(new_scans()), 60), "no scans from the new bridge"
        back = next(t for t, _ in listen["scan"] if t > down)
        start_episode(session, ns, listen, "second")
        assert runtime.running(), "the runtime had to be restarted"
        assert wait_until(lambda: listen.runtime_state() == "navigating", 5)
        report(
            "bridge_killed", zero_after_s=round(delay, 3), bridge_restart_s=round(back - down, 1)
        )


@needs_stack
def test_runtime_killed_bridge_command_timeout_stops_the_robot() -> None:
    pytest.importorskip("pybullet")
    from sim_bridge.bridge.config import BridgeConfig
    from sim_bridge.bridge.node import Bridge

    port = free_loopback_port()
    ns = f"x{port}"
    config = BridgeConfig(world=int(WORLD), port=port, ns=ns, time_limit_s=600)
    conf = zenoh_config(connect=peer_connect(port))
    with Bridge(config) as bridge:
        bridge.start()
        with Launcher() as launcher, open_session(conf) as session:
            runtime = spawn_runtime(launcher, port, ns)
            listen = Listener(session, ns)
            launcher.wait_for(lambda: listen["cmd_wheels"], "runtime not up", 60)
            start_episode(session, ns, listen, "first")
            assert wait_until(lambda: bridge.sim.wheel_command != (0.0, 0.0), 5)
            timeouts = bridge.stats.command_timeouts
            last_cmd = listen["cmd_wheels"][-1][0]
            launcher.kill(runtime)  # SIGKILL: no final zero command
            killed = time.monotonic()
            assert wait_until(lambda: bridge.sim.wheel_command == (0.0, 0.0), 3)
            stopped = time.monotonic()
            assert bridge.stats.command_timeouts == timeouts + 1
            assert stopped - last_cmd <= bridge.config.cmd_timeout_s + SLACK_S + 0.1
            # The robot really stops (the wheels spin down within a fraction of a second).
            assert wait_until(lambda: abs(listen["odom"][-1][1].vx) < 0.02, 2)
            assert bridge.sim.wheel_command == (0.0, 0.0)
    report("runtime_killed", zero_after_last_cmd_s=round(stopped - last_cmd, 3),
           zero_after_kill_s=round(stopped - killed, 3))  # fmt: skip


def test_a_stuck_ll_thread_is_stopped_by_the_watchdog() -> None:
    # The LL thread hangs (an inference that never returns): the watchdog loop, which runs on
    # its own thread at the LL rate, commands zero once stall_timeout_s passes without a command.
    from pew_runtime.wire.types import GoalPose, Image

    clock = FakeClock()
    cfg = RuntimeConfig()
    out = MemoryOutputs(clock)
    rt = Runtime(stub_models(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    rt.inputs.goal.offer(GoalPose(0.0, 4.0, 0.0))
    rt.inputs.odom.offer(Odometry(0.0, 0.0, 0.0, 0.0))
    rt.inputs.image.offer(Image(0.0, np.zeros((128, 128, 3), np.uint8)))
    rt.inputs.scan.offer(Scan.for_spec(0.0, OPEN_ROOM, SPEC))
    rt.pew_tick(0.0)
    rt.hl_tick(0.0)
    rt.ll_tick(0.0)
    assert nonzero(out.of("cmd_wheels")[-1][0])
    stall = cfg.watchdog.stall_timeout_s
    clock.advance(stall - 0.05)
    rt.watchdog_tick(clock.now())
    assert nonzero(out.of("cmd_wheels")[-1][0]) and rt.snapshot()["counts"]["stalls"] == 0
    clock.advance(0.1)  # past the stall timeout, no LL command since
    rt.watchdog_tick(clock.now())
    cmd, when = out.of("cmd_wheels")[-1]
    assert not nonzero(cmd) and when - 0.0 <= stall + PERIOD
    assert rt.snapshot()["counts"]["stalls"] == 1

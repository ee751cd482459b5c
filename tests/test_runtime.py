"""The onboard runtime: watchdog and alignment under a fake clock, lockstep determinism, and the
real thing over loopback zenoh with freshly initialised exported models (bad input, stopped
streams, a goal, SIGTERM, refused models).

Every zenoh session here obeys the network rule (multicast off, 127.0.0.1 only) and uses its
own free port, never 7447.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from helpers import (
    OPEN_ROOM,
    OUT_TOPICS,
    SPEC,
    FakeRobot,
    MemoryOutputs,
    Recorder,
    StubModel,
    fake_runtime,
    nonzero,
    recorder,
    runtime_config,
    stub_models,
    wait_until,
)

from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.contract.models import load_model_set
from pew_runtime.node import run_cli
from pew_runtime.node.config import ConfigError, RuntimeConfig, load_config
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    LatestValue,
    Publisher,
    check_network_rule,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import Clock, GoalPose, Image, Odometry, Scan, WheelCommand
from sim_bridge.stack.launch import Launcher

pytestmark = pytest.mark.timeout(90)

REPO = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------------------------
# Fixtures: models, sessions, a fake robot
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Freshly initialised pew (tiny), hl and ll networks, exported as 'pew-nav export' does."""

    from export.manifest import write_manifest
    from export.pipeline import ExportOptions, export_network
    from training.nets.checkpoint import load_checkpoint, save_fresh_checkpoint
    from training.nets.pew import PewNetConfig

    root = tmp_path_factory.mktemp("models")
    nets = {
        "pew": PewNetConfig.preset("tiny").to_dict(),
        "ll": {"hidden": 32},
        "hl": {"hidden": [32, 16]},
    }
    done = []
    for role, net in nets.items():
        ckpt = save_fresh_checkpoint(root / f"{role}.pt", role, SPEC, net)
        module, spec, state = load_checkpoint(ckpt)
        out = root / f"{role}.onnx"
        # Few parity samples: these tests are about the runtime, test_export checks parity.
        options = ExportOptions(samples=8)
        done.append(export_network(module, state, role=role, spec=spec, source=ckpt,
                                   out_path=out, options=options))  # fmt: skip
        ckpt.unlink()
    write_manifest(root, done)
    return root


@pytest.fixture(scope="module")
def models(models_dir: Path) -> dict[str, Any]:
    return load_model_set(models_dir, SPEC)


# ----------------------------------------------------------------------------------------------
# Fake clock: watchdog and phase alignment exactly
# ----------------------------------------------------------------------------------------------


def test_watchdog_stops_within_one_period_of_stale_scans_under_a_fake_clock() -> None:
    clock = FakeClock()
    # PEW and HL ticked by hand at 5 Hz below: their own loops' mode.
    rt, out = fake_runtime(clock, scheduled_config())
    inputs = rt.inputs
    scan_times = [0.043 + 0.1 * i for i in range(20)]  # 10 Hz, last at 1.943 s, then silence
    for t in scan_times:
        clock.call_at(t, lambda t=t: inputs.scan.offer(Scan.for_spec(t, OPEN_ROOM, SPEC)))
    for i in range(200):  # odometry keeps flowing at 50 Hz
        clock.call_at(0.02 * i, lambda i=i: inputs.odom.offer(Odometry(0.02 * i, 0.0, 0.0, 0.0)))
        clock.call_at(
            0.02 * i,
            lambda i=i: inputs.image.offer(Image(0.02 * i, np.zeros((128, 128, 3), np.uint8))),
        )
    clock.call_at(0.0, lambda: inputs.goal.offer(GoalPose(0.0, 5.0, 0.0)))
    for i in range(20):  # PEW and HL at 5 Hz, driven by the same clock
        clock.call_at(0.01 + 0.2 * i, lambda: rt.pew_tick(clock.now()))
        clock.call_at(0.015 + 0.2 * i, lambda: rt.hl_tick(clock.now()))
    rt.ll_loop.start(at=0.0)
    while clock.now() < 3.5:
        assert rt.ll_iteration()

    cmds = out.of("cmd_wheels")
    moving = [(c, t) for c, t in cmds if nonzero(c)]
    assert moving, "the stub LL should have driven"
    # Phase alignment: once locked, each scan is answered the moment it arrives (zero work
    # time under the fake clock), stamped with that scan's stamp. (Ticks after the stream
    # stops re-use the newest scan while it is fresh, so later answers repeat a stamp.)
    first_answer: dict[float, float] = {}
    for c, t in moving:
        first_answer.setdefault(c.stamp, t)
    assert len(first_answer) >= 15
    for stamp, t in first_answer.items():
        assert t == pytest.approx(stamp, abs=1e-9)
    last_scan = scan_times[-1]
    stale_at = last_scan + rt.config.watchdog.scan_timeout_s
    first_zero = min(t for c, t in cmds if t > last_scan and not nonzero(c))
    assert stale_at < first_zero <= stale_at + SPEC.control.ll_period_s
    assert all(not nonzero(c) for c, t in cmds if t >= first_zero)
    assert rt.state() == NavState.STALE
    # The loop kept its rate with no scans: one command per period.
    gaps = np.diff([t for _, t in cmds if t > last_scan])
    np.testing.assert_allclose(gaps, SPEC.control.ll_period_s, atol=1e-9)
    snap = rt.snapshot()
    assert snap["counts"]["stale_stops"] == 1 and snap["navigation"]["decisions"] >= 1


def test_arrival_contact_and_new_goal_under_a_fake_clock() -> None:
    clock = FakeClock()
    rt, out = fake_runtime(clock)
    inputs = rt.inputs

    def feed(t: float, x: float, ranges: np.ndarray = OPEN_ROOM) -> None:
        inputs.odom.offer(Odometry(t, x, 0.0, 0.0))
        inputs.scan.offer(Scan.for_spec(t, ranges, SPEC))
        inputs.image.offer(Image(t, np.zeros((128, 128, 3), np.uint8)))

    inputs.goal.offer(GoalPose(0.0, 1.0, 0.0))
    feed(0.0, 0.0)
    rt.pew_tick(0.0)
    rt.hl_tick(0.0)
    rt.ll_tick(0.0)
    assert rt.state() == NavState.NAVIGATING and nonzero(out.of("cmd_wheels")[-1][0])
    sub = out.of("subgoal")[-1][0]
    assert (sub.x, sub.y) == pytest.approx((1.0, 0.0))  # action 4: the grid centre, 1 m ahead
    feed(0.1, 0.8)  # within goal_radius (0.30 m) of the goal
    rt.ll_tick(0.1)
    assert rt.state() == NavState.ARRIVED and not nonzero(out.of("cmd_wheels")[-1][0])
    inputs.goal.offer(GoalPose(0.0, 1.0, 0.0))  # the same goal re-sent: not a new goal
    rt.ll_tick(0.1)
    assert rt.state() == NavState.ARRIVED and rt.snapshot()["counts"]["goal_repeats"] == 1
    inputs.goal.offer(GoalPose(0.2, 5.0, 0.0))  # a new goal replaces the old
    close = OPEN_ROOM.copy()
    close[100] = 0.1  # something inside the robot's body radius
    feed(0.2, 0.8, close)
    rt.ll_tick(0.2)
    snap = rt.snapshot()
    assert rt.state() == NavState.FAILED and "contact" in snap["navigation"]["reason"]
    assert not nonzero(out.of("cmd_wheels")[-1][0])
    assert snap["navigation"]["goals"] == 2 and snap["navigation"]["arrivals"] == 1


def test_real_time_decision_comes_in_the_tick_the_subgoal_ends() -> None:
    """navigation.decisions = "subgoal-end" (the default) in real time: the LL tick that finds
    the subgoal reached runs PEW and the HL first and steers to the new subgoal at once, as the
    training env does; "schedule" leaves the robot on the old subgoal until the HL's tick."""
    outcomes = {}
    for decisions in ("subgoal-end", "schedule"):
        clock = FakeClock()
        cfg = RuntimeConfig()
        cfg = dataclasses.replace(
            cfg, navigation=dataclasses.replace(cfg.navigation, decisions=decisions)
        )
        rt, out = fake_runtime(clock, cfg)
        inputs = rt.inputs

        def feed(t: float, x: float, inputs: Inputs = inputs) -> None:
            inputs.odom.offer(Odometry(t, x, 0.0, 0.0))
            inputs.scan.offer(Scan.for_spec(t, OPEN_ROOM, SPEC))
            inputs.image.offer(Image(t, np.zeros((128, 128, 3), np.uint8)))

        inputs.goal.offer(GoalPose(0.0, 5.0, 0.0))
        feed(0.0, 0.0)
        rt.control_tick(0.0)  # no subgoal yet: decided here in subgoal-end mode
        first = len(out.of("subgoal"))
        feed(0.1, 0.95)  # within subgoal_radius of the first subgoal (1 m ahead)
        rt.control_tick(0.1)
        subs = [m for m, _ in out.of("subgoal")]
        outcomes[decisions] = (first, subs, rt.models["pew"].calls)
    first, subs, pew_calls = outcomes["subgoal-end"]
    assert first == 1 and len(subs) == 2  # one decision per ended subgoal, in its own tick
    assert (subs[1].x, subs[1].y) == pytest.approx((1.95, 0.0))  # the next, 1 m on
    assert pew_calls == 2  # PEW only for the two decisions
    first, subs, pew_calls = outcomes["schedule"]
    assert first == 0 and not subs and pew_calls == 0  # only the loops' own ticks decide


def test_rotation_subgoal_runs_the_rotation_controller() -> None:
    clock = FakeClock()
    cfg = RuntimeConfig()
    outputs = MemoryOutputs(clock)
    models = stub_models(action=SPEC.subgoals.n_grid)  # the first rotation: +pi/7
    rt = Runtime(models, Inputs.create(SPEC, cfg, clock), outputs, SPEC, cfg, clock=clock)
    inputs = rt.inputs
    inputs.goal.offer(GoalPose(0.0, 5.0, 0.0))
    yaw, t = 0.0, 0.0
    for step in range(40):
        inputs.odom.offer(Odometry(t, 0.0, 0.0, yaw))
        inputs.scan.offer(Scan.for_spec(t, OPEN_ROOM, SPEC))
        inputs.image.offer(Image(t, np.zeros((128, 128, 3), np.uint8)))
        if step % 2 == 0:
            rt.pew_tick(t)
            rt.hl_tick(t)
        rt.ll_tick(t)
        cmd = outputs.of("cmd_wheels")[-1][0]
        yaw += wheels_to_body(np.array(cmd.velocity), SPEC)[1] * 0.1
        t = round(t + 0.1, 6)
        clock.advance(0.1)
    assert models["ll"].calls == 0  # the LL network never ran during turns
    assert models["hl"].calls >= 2  # each finished turn made room for a new decision
    assert rt.snapshot()["navigation"]["rotated"] >= 1
    sub = outputs.of("subgoal")[0][0]
    assert (sub.x, sub.y) == (0.0, 0.0)  # a rotation publishes the current position


# ----------------------------------------------------------------------------------------------
# Lockstep (sim time): one answer per scan, deterministic
# ----------------------------------------------------------------------------------------------


def scheduled_config(base: RuntimeConfig | None = None) -> RuntimeConfig:
    """``navigation.decisions = "schedule"``: PEW and HL on their own fixed-rate loops."""
    base = base or RuntimeConfig()
    return dataclasses.replace(
        base, navigation=dataclasses.replace(base.navigation, decisions="schedule")
    )


def lockstep_episode(models: dict[str, Any], steps: int = 40) -> tuple[list, dict]:
    clock = FakeClock()
    cfg = dataclasses.replace(
        scheduled_config(), sim=dataclasses.replace(RuntimeConfig().sim, enabled=True)
    )
    outputs = MemoryOutputs(clock)
    rt = Runtime(models, Inputs.create(SPEC, cfg, clock), outputs, SPEC, cfg, clock=clock)
    inputs, pose, rng = rt.inputs, np.zeros(3), np.random.default_rng(3)
    # In lockstep a goal is taken from the first step stamped after it.
    inputs.goal.offer(GoalPose(0.0, 4.0, 1.0))
    for step in range(steps):
        t = round((step + 1) * 0.1, 6)
        inputs.clock.offer(Clock(t))
        inputs.odom.offer(Odometry(t, *pose))
        if step % 2 == 0:
            inputs.image.offer(Image(t, rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)))
        inputs.scan.offer(Scan.for_spec(t, OPEN_ROOM - 0.01 * step, SPEC))
        assert rt.sim_step(wait_s=0.0)
        cmd = outputs.of("cmd_wheels")[-1][0]
        v, w = wheels_to_body(np.array(cmd.velocity), SPEC)
        pose = pose + np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w]) * 0.1
    return [(topic, encode(msg)) for topic, msg, _ in outputs.sent], rt.snapshot()


def test_lockstep_answers_every_scan_once_and_is_deterministic(models: dict[str, Any]) -> None:
    first, snap = lockstep_episode(models)
    second, _ = lockstep_episode(models)
    assert first == second  # byte for byte, subgoals and PEW values included
    cmds = [decode(WheelCommand, b) for topic, b in first if topic == "cmd_wheels"]
    assert [c.stamp for c in cmds] == [round(i * 0.1, 6) for i in range(1, 41)]
    assert any(nonzero(c) for c in cmds)
    assert snap["sim"]["hl_ticks"] == 20 and snap["sim"]["pew_ticks"] == 20  # every 2 LL ticks
    assert snap["counts"]["sim_odom_unsynced"] == 0 and snap["counts"]["errors"] == 0


def test_lockstep_takes_a_goal_the_same_whether_it_arrives_before_or_after_its_scan(
    models: dict[str, Any],
) -> None:
    """The bridge sends an episode's goal just before a scan with the goal's stamp, and zenoh
    keeps no order across keys: the runtime may see that scan first. Either way the goal is
    taken at the next step, so the whole episode's output is the same byte for byte."""

    def episode(goal_first: bool) -> list[tuple[str, bytes]]:
        clock = FakeClock()
        cfg = dataclasses.replace(
            RuntimeConfig(), sim=dataclasses.replace(RuntimeConfig().sim, enabled=True)
        )
        outputs = MemoryOutputs(clock)
        rt = Runtime(models, Inputs.create(SPEC, cfg, clock), outputs, SPEC, cfg, clock=clock)
        inputs, pose = rt.inputs, np.zeros(3)
        goal = GoalPose(0.0, 4.0, 1.0)
        for step in range(12):
            t = round(step * 0.1, 6)
            inputs.clock.offer(Clock(t))
            inputs.odom.offer(Odometry(t, *pose))
            inputs.image.offer(Image(t, np.full((128, 128, 3), 90, np.uint8)))
            if step == 0 and goal_first:
                inputs.goal.offer(goal)
            inputs.scan.offer(Scan.for_spec(t, OPEN_ROOM, SPEC))
            if step == 0 and not goal_first:
                inputs.goal.offer(goal)  # overtaken by the scan on the wire
            assert rt.sim_step(wait_s=0.0)
            v, w = wheels_to_body(np.array(outputs.of("cmd_wheels")[-1][0].velocity), SPEC)
            pose = pose + np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w]) * 0.1
        return [(topic, encode(msg)) for topic, msg, _ in outputs.sent]

    before, after = episode(goal_first=True), episode(goal_first=False)
    assert before == after
    commands = [decode(WheelCommand, b) for topic, b in before if topic == "cmd_wheels"]
    assert not nonzero(commands[0]) and any(nonzero(c) for c in commands[1:])


# ----------------------------------------------------------------------------------------------
# Over loopback zenoh with exported models
# ----------------------------------------------------------------------------------------------


@pytest.fixture()
def live(
    models: dict[str, Any], bridge: zenoh.Session, port: int
) -> Iterator[tuple[Runtime, FakeRobot, Recorder]]:
    ns = f"t{port}"
    cfg = runtime_config(port, ns)
    conf = zenoh_config(listen=cfg.zenoh.listen, connect=cfg.zenoh.connect)
    assert check_network_rule(conf) == []
    rec = recorder(bridge, ns)
    with open_session(conf) as session:
        rt = zenoh_runtime(session, models, SPEC, cfg)
        with FakeRobot(bridge, ns) as robot, rt:
            # Declarations propagate asynchronously: wait until both directions are up, or a
            # goal published at once could reach nobody.
            assert wait_until(lambda: rt.inputs.goal.arrivals or rt.inputs.odom.valid, 10)
            assert wait_until(lambda: rec["cmd_wheels"], 10)
            yield rt, robot, rec
        assert rt.stopped


def test_goal_gives_subgoals_and_wheel_commands(live: tuple[Runtime, FakeRobot, Recorder]) -> None:
    rt, robot, rec = live
    assert wait_until(lambda: len(rec["cmd_wheels"]) >= 3)
    assert all(not nonzero(c) for _, c in rec["cmd_wheels"])  # idle: no goal, zero wheels
    robot.goal(4.0, 1.0)
    assert wait_until(lambda: rec["subgoal"] and any(nonzero(c) for _, c in rec["cmd_wheels"]))
    assert wait_until(lambda: np.hypot(*robot.pose[:2]) > 0.02 or abs(robot.pose[2]) > 0.05)
    assert rec["pew_values"] and rec["pew_values"][-1][1].values.shape == (9, 5)
    assert rt.state() == NavState.NAVIGATING
    # Every command answers a scan that was sent, and most of them within a few ms of it.
    sent = dict(robot.scan_times)
    cmds = rec["cmd_wheels"]
    assert all(c.stamp in sent or c.stamp == 0.0 for _, c in cmds)
    assert wait_until(lambda: rec["diagnostics"], timeout=3)
    names = {s.name for s in rec["diagnostics"][-1][1].status}
    assert {"pew_runtime: navigation", "pew_runtime: ll loop", "pew_runtime: inputs"} <= names
    snap = rt.snapshot()
    assert snap["loops"]["ll"].aligned >= 0.5 * snap["loops"]["ll"].ticks
    assert snap["data_age"][0] < 0.05  # phase-aligned: the LL acts on fresh scans
    assert snap["counts"]["errors"] == 0


def test_bad_input_is_counted_and_stale_scans_stop_the_wheels(
    live: tuple[Runtime, FakeRobot, Recorder],
) -> None:
    rt, robot, rec = live
    robot.goal(4.0, 0.0)
    assert wait_until(lambda: any(nonzero(c) for _, c in rec["cmd_wheels"]))
    garbage = b"\x00\x01\x00\x00not a message at all"
    nan = np.full(SPEC.lidar.beams, np.nan, np.float32)
    bad = [
        *((name, garbage) for name in ("scan", "odom", "image", "goal")),
        ("scan", Scan.for_spec(0.0, nan, SPEC)),
        ("scan", Scan.for_spec(0.0, np.ones(100, np.float32), SPEC)),  # short scan
        # Other sizes and bgr8 are adapted (test_sensor_adapt); these cannot be.
        ("image", Image(0.0, np.zeros((0, 64, 3), np.uint8))),  # empty
        ("image", Image(0.0, np.zeros((128, 128, 1), np.uint8), encoding="mono8")),
        ("odom", Odometry(0.0, math.nan, 0.0, 0.0)),
    ]
    counts = lambda: rt.snapshot()["inputs"]  # noqa: E731

    def all_counted() -> bool:
        c = counts()
        return (
            c["image"]["invalid"] >= 2
            and c["scan"]["invalid"] >= 2
            and c["odom"]["invalid"] >= 1
            and all(c[n]["undecodable"] >= 1 for n in ("scan", "odom", "image", "goal"))
        )

    # Publishers drop under congestion (a loaded machine), so inject until all were counted.
    for _ in range(20):
        for name, msg in bad:
            robot.put(name, msg)
        if wait_until(all_counted, timeout=0.5):
            break
    assert all_counted()
    assert rt.alive and rt.snapshot()["counts"]["errors"] == 0
    assert wait_until(lambda: any(nonzero(c) for _, c in rec["cmd_wheels"][-3:]))  # still driving

    # Only NaN scans from now on: invalid is no scan, so the watchdog stops the wheels.
    robot.scan_fn = lambda t: Scan.for_spec(t, nan, SPEC)
    t_bad = time.monotonic()
    assert wait_until(lambda: rt.state() == NavState.STALE, timeout=3)

    def zeros_since_stale() -> list[float]:
        return [t for t, c in rec["cmd_wheels"] if t > t_bad + 0.4 and not nonzero(c)]

    assert wait_until(zeros_since_stale, timeout=1)
    # threshold + one period + scheduling noise on a loaded machine
    assert zeros_since_stale()[0] - t_bad < 0.5 + 0.1 + 0.25
    # Stopped scan stream: still zero, still ticking.
    robot.scans = False
    robot.wait_ticks(1)
    off = time.monotonic()
    assert wait_until(lambda: len([t for t, _ in rec["cmd_wheels"] if t > off]) >= 3)
    assert all(not nonzero(c) for t, c in rec["cmd_wheels"] if t > off)
    # Good scans again: it drives again.
    robot.scan_fn = lambda t: Scan.for_spec(t, OPEN_ROOM, SPEC)
    robot.scans = True
    assert wait_until(lambda: rt.state() == NavState.NAVIGATING, timeout=3)

    def reported() -> dict[str, str]:  # the inputs in the newest diagnostics message
        diag = rec["diagnostics"][-1][1]
        return next(s for s in diag.status if s.name == "pew_runtime: inputs").values

    # Diagnostics go out at 1 Hz: the next one reports the counts.
    assert wait_until(lambda: int(reported()["scan_invalid"]) >= 2, 3)
    assert "scan_last_problem" in reported()


def test_runtime_stop_sends_zero_last(live: tuple[Runtime, FakeRobot, Recorder]) -> None:
    rt, robot, rec = live
    robot.goal(4.0, 0.0)
    assert wait_until(lambda: any(nonzero(c) for _, c in rec["cmd_wheels"]))
    rt.stop()
    # Nothing is published after stop() returns, and one publisher's samples arrive in order:
    # once the zero is the newest it stays the last.
    assert wait_until(lambda: not nonzero(rec["cmd_wheels"][-1][1]))


def test_lockstep_over_zenoh_answers_each_scan(
    models: dict[str, Any], bridge: zenoh.Session, port: int
) -> None:
    ns = f"s{port}"
    cfg = runtime_config(port, ns, sim=dataclasses.replace(RuntimeConfig().sim, enabled=True))
    k = keys(ns)
    block = zenoh.CongestionControl.BLOCK  # as the bridge in lockstep: never drop a step
    pubs = {
        n: Publisher(bridge, getattr(k, n), congestion_control=block)
        for n in ("clock", "odom", "image", "scan", "goal")
    }
    answers = LatestValue(bridge, k.cmd_wheels, WheelCommand)

    def step(t: float, image: bool) -> None:
        pubs["clock"].put(Clock(t))
        pubs["odom"].put(Odometry(t, 0.0, 0.0, 0.0))
        if image:
            pubs["image"].put(Image(t, np.zeros((128, 128, 3), np.uint8)))
        pubs["scan"].put(Scan.for_spec(t, OPEN_ROOM, SPEC))

    with (
        open_session(zenoh_config(connect=cfg.zenoh.connect)) as session,
        zenoh_runtime(session, models, SPEC, cfg) as rt,
    ):
        # Declarations propagate asynchronously in both directions: repeat the first step
        # until it is answered (as an evaluation harness waits for the runtime).
        assert wait_until(lambda: step(0.0, True) or answers.latest(), timeout=10)
        assert wait_until(
            lambda: pubs["goal"].put(GoalPose(0.0, 3.0, 0.0)) or rt.inputs.goal.latest()
        )
        # One step more, answered: the answers to the repeated first step all landed before it
        # (the runtime answers in order, and one publisher's samples arrive in order).
        step(0.1, image=False)
        assert wait_until(lambda: answers.latest().value.stamp == 0.1)
        base, steps_before = answers.latest().seq, rt.snapshot()["counts"]["sim_steps"]
        for i in range(2, 23):
            t = round(0.1 * i, 6)
            seq = answers.latest().seq
            step(t, image=i % 2 == 0)
            got = answers.wait_newer(seq, timeout=5.0)
            assert got is not None and got.value.stamp == t
        # exactly one answer per scan, none extra (an extra one for a step would have come
        # before the next step's answer)
        assert answers.latest().seq == base + 21
        assert rt.snapshot()["counts"]["sim_steps"] == steps_before + 21
        assert rt.snapshot()["navigation"]["decisions"] >= 1


# ----------------------------------------------------------------------------------------------
# The CLI: refused models, SIGTERM
# ----------------------------------------------------------------------------------------------


def nothing_published(session: zenoh.Session, run: Callable[[], int]) -> tuple[int, list[str]]:
    heard: list[str] = []
    sub = session.declare_subscriber("**", lambda s: heard.append(str(s.key_expr)))
    rc = run()
    # A grace period for anything still in flight from a process that has exited: no event
    # marks the arrival of what was never sent.
    time.sleep(0.3)
    sub.undeclare()
    return rc, heard


def test_refused_models_exit_nonzero_and_publish_nothing(
    models_dir: Path,
    bridge: zenoh.Session,
    port: int,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    connect = ["--connect", f"tcp/127.0.0.1:{port}", "--ns", f"r{port}"]
    rc, heard = nothing_published(
        bridge, lambda: run_cli.main(["--models", str(tmp_path / "none"), *connect])
    )
    assert rc == 1 and not heard
    assert "no manifest.json" in capsys.readouterr().err

    # A robot whose lidar differs from the one the models were trained for.
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(
        dataclasses.replace(SPEC, lidar=dataclasses.replace(SPEC.lidar, policy_beams=20)).to_json()
    )
    config = tmp_path / "robot.toml"
    config.write_text(f'spec_file = "{spec_file}"\n')
    rc, heard = nothing_published(
        bridge,
        lambda: run_cli.main(["--models", str(models_dir), "--config", str(config), *connect]),
    )
    err = capsys.readouterr().err
    assert rc == 1 and not heard
    assert "different spec" in err and "lidar.policy_beams: 20 != 40" in err

    # A model file that does not match its manifest (damaged copy).
    damaged = tmp_path / "damaged"
    shutil.copytree(models_dir, damaged)
    with open(damaged / "ll.onnx", "ab") as fh:
        fh.write(b"\0")
    rc, heard = nothing_published(
        bridge, lambda: run_cli.main(["--models", str(damaged), *connect])
    )
    assert rc == 1 and not heard and "does not match manifest.json" in capsys.readouterr().err


def test_sigterm_sends_zero_as_the_last_command(
    models_dir: Path, bridge: zenoh.Session, port: int
) -> None:
    ns = f"p{port}"
    rec = recorder(bridge, ns)
    cmd = [sys.executable, "-m", "pew_runtime.cli.dispatch", "run", "--models", str(models_dir),
           "--connect", f"tcp/127.0.0.1:{port}", "--ns", ns]  # fmt: skip
    with Launcher() as launcher, FakeRobot(bridge, ns) as robot:
        proc = launcher.start("pew-nav run", cmd, cwd=REPO)
        launcher.wait_for(lambda: rec["cmd_wheels"], "runtime never started", 30)
        robot.goal(4.0, 1.0)
        assert wait_until(lambda: any(nonzero(c) for _, c in rec["cmd_wheels"]), timeout=10)
        returncode = launcher.stop(proc, timeout_s=15)  # SIGTERM
        err = proc.output()

        def zero_is_last() -> bool:
            everything = [(t, name, m) for name in OUT_TOPICS for t, m in rec[name]]
            _, name, msg = max(everything, key=lambda e: e[0])
            return name == "cmd_wheels" and not nonzero(msg)

        # The zero command is the last message of all, on every topic the runtime publishes
        # (sent last, on one session: what was sent before it arrived before it).
        assert wait_until(zero_is_last)
    assert returncode == 0, err
    assert "stopped (SIGTERM)" in err
    assert any(nonzero(c) for _, c in rec["cmd_wheels"])


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------


def test_config_reads_toml_and_refuses_mistakes(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(
        'namespace = "fleet/robot3"\n[watchdog]\nscan_timeout_s = 1\n'
        '[zenoh]\nconnect = ["tcp/127.0.0.1:7500"]\n[navigation]\ncontact_distance_m = 0\n'
    )
    cfg = load_config(path)
    assert cfg.namespace == "fleet/robot3" and cfg.watchdog.scan_timeout_s == 1.0
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7500",) and cfg.navigation.contact_distance_m == 0
    again = tmp_path / "again.toml"
    again.write_text(cfg.to_toml())
    assert load_config(again) == cfg
    for text, message in [
        ("[watchdog]\nscan_timout_s = 1\n", "unknown config key(s): watchdog.scan_timout_s"),
        ("[watchdog]\nscan_timeout_s = -1\n", "watchdog.scan_timeout_s must be"),
        ('[loops]\nstats_window = "big"\n', "loops.stats_window must be int"),
        ("namespace = 'a b'\n", "namespace"),
        ("[models\n", "not valid TOML"),
    ]:
        path.write_text(text)
        with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
            load_config(path)
    assert load_config(None) == RuntimeConfig()


def test_docs_describe_every_config_field() -> None:
    text = (REPO / "docs" / "runtime.md").read_text()
    cfg = RuntimeConfig().to_dict()
    for key, value in cfg.items():
        names = [f"{key}.{k}" for k in value] if isinstance(value, dict) else [key]
        for name in names:
            assert f"`{name}`" in text, f"docs/runtime.md does not describe {name}"
    assert json.loads(json.dumps(cfg))  # plain data, printable as the resolved config


def test_runtime_imports_neither_torch_nor_pybullet() -> None:
    code = (
        "import sys, pew_runtime.node.run_cli, pew_runtime.node, pew_runtime.node.loops, "
        "pew_runtime.node.config; "
        "print(sorted(m for m in ('torch', 'pybullet', 'sim_bridge', 'training') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_cli_runs_for_a_duration_in_process(
    models_dir: Path, bridge: zenoh.Session, port: int, capsys: pytest.CaptureFixture[str]
) -> None:
    ns = f"d{port}"
    rec = recorder(bridge, ns)
    handler, interval = signal.getsignal(signal.SIGTERM), sys.getswitchinterval()
    argv = ["--models", str(models_dir), "--connect", f"tcp/127.0.0.1:{port}", "--ns", ns]
    assert run_cli.main([*argv, "--duration", "1.0"]) == 0
    assert wait_until(lambda: rec["cmd_wheels"] and not nonzero(rec["cmd_wheels"][-1][1]))
    assert "stopped (duration elapsed)" in capsys.readouterr().err
    assert len(rec["cmd_wheels"]) >= 3
    # The process is handed back as it was: signal handlers and the GIL switch interval.
    assert signal.getsignal(signal.SIGTERM) == handler and sys.getswitchinterval() == interval
    assert run_cli.main(["--print-config", "--ns", "x"]) == 0
    assert 'namespace = "x"' in capsys.readouterr().out
    assert run_cli.main(["--ns", "bad ns", "--models", "m"]) == 2


def test_prewarm_is_a_dry_tick_that_changes_nothing() -> None:
    """The dry LL tick before a scan runs the LL network on the newest inputs but publishes
    nothing and changes no state or count; a failing network is counted, never raised."""
    clock = FakeClock()
    rt, out = fake_runtime(clock)
    inputs = rt.inputs
    inputs.goal.offer(GoalPose(0.0, 3.0, 0.0))
    inputs.odom.offer(Odometry(0.0, 0.0, 0.0, 0.0))
    inputs.scan.offer_bytes(encode(Scan.for_spec(0.0, OPEN_ROOM, SPEC)))
    inputs.image.offer(Image(0.0, np.zeros((128, 128, 3), np.uint8)))
    assert not rt.ll_prewarm()  # no subgoal yet: the tick would command zero, nothing to warm
    rt.pew_tick(0.0)
    rt.hl_tick(0.0)  # a grid subgoal (stub action 4)
    assert rt.nav.subgoal is not None and rt.nav.subgoal.rotation is None
    before_sent, before = len(out.sent), json.dumps(rt.snapshot(), sort_keys=True, default=str)
    ll = rt.models["ll"]
    assert isinstance(ll, StubModel)
    calls = ll.calls
    assert rt.ll_prewarm()  # a grid subgoal: the next tick runs the network, worth warming
    assert ll.calls == calls + 1  # the network ran, on the tick's own observation shape
    assert len(out.sent) == before_sent
    assert json.dumps(rt.snapshot(), sort_keys=True, default=str) == before

    def broken(**_: np.ndarray) -> dict[str, np.ndarray]:
        raise RuntimeError("session gone")

    rt.models["ll"] = StubModel(broken)
    assert not rt.ll_prewarm()  # must not raise
    assert rt.counts["prewarm_errors"] == 1 and "ll prewarm" in rt.faults.last_prewarm_error
    assert rt.last_error == ""  # a warm-up is not a loop error
    assert len(out.sent) == before_sent and rt.nav.state == NavState.NAVIGATING


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux CPU affinity")
def test_loops_cpus_pins_every_thread_and_refuses_cpus_it_cannot_have(
    models_dir: Path, bridge: zenoh.Session, port: int, tmp_path: Path
) -> None:
    ns = f"c{port}"
    rec = recorder(bridge, ns)
    usable = sorted(os.sched_getaffinity(0))
    cpu, other = usable[0], usable[-1]
    config = tmp_path / "pin.toml"
    # pew_cpus: PEW on its own loop, so decisions on the schedule.
    config.write_text(
        f'[loops]\ncpus = [{cpu}]\npew_cpus = [{other}]\n[navigation]\ndecisions = "schedule"\n'
    )
    cmd = [sys.executable, "-m", "pew_runtime.cli.dispatch", "run", "--models", str(models_dir),
           "--connect", f"tcp/127.0.0.1:{port}", "--ns", ns, "--config", str(config)]  # fmt: skip
    with Launcher() as launcher:
        proc = launcher.start("pew-nav run", cmd, cwd=REPO)
        launcher.wait_for(lambda: rec["cmd_wheels"], "runtime never started", 30)
        allowed = {
            task.name: os.sched_getaffinity(int(task.name))
            for task in Path(f"/proc/{proc.pid}/task").iterdir()
        }
    # zenoh's threads too (created after the pin), not only the runtime's own; the PEW thread
    # alone on its own CPU (the same one on a 1-CPU machine).
    assert len(allowed) >= 6, allowed
    off_pin = [tid for tid, cpus in allowed.items() if cpus != {cpu}]
    assert all(allowed[tid] == {other} for tid in off_pin), allowed
    assert len(off_pin) == (1 if other != cpu else 0), allowed
    config.write_text("[loops]\ncpus = [4096]\n")
    bad = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "loops.cpus [4096]" in bad.stderr

"""The pybullet robot bridge over zenoh: sensors at their rates, commands, lockstep, episodes.

Bridges run in-process (a background thread) on their own free loopback port; the "runtime" is
a tiny scripted zenoh peer. Every session obeys the network rule (multicast off, 127.0.0.1).
"""

from __future__ import annotations

import itertools
import math
import os
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from helpers import wait_until

pytest.importorskip("pybullet")

import zenoh

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.wire.codec import decode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    check_network_rule,
    free_loopback_port,
    peer_connect,
    zenoh_config,
)
from pew_runtime.wire.types import Clock, Diagnostics, GoalPose, Image, Odometry, Scan, WheelCommand
from sim_bridge.bridge import protocol as ep
from sim_bridge.bridge.config import BridgeConfig
from sim_bridge.bridge.node import Bridge
from sim_bridge.stack.launch import Launcher
from sim_bridge.worlds.floorplan import Box, World

pytestmark = pytest.mark.timeout(60)

K = keys("robot0")
WALL = 0.1
SPEED = DEFAULT_SPEC.robot.max_wheel_speed
PERIOD = DEFAULT_SPEC.control.ll_period_s


def room() -> World:
    """5 x 3 m walled room: home pose (most clearance) is its centre, facing +x."""
    w, h = 5.0, 3.0
    walls = (
        Box(w / 2, WALL / 2, w / 2, WALL / 2),
        Box(w / 2, h - WALL / 2, w / 2, WALL / 2),
        Box(WALL / 2, h / 2, WALL / 2, h / 2),
        Box(w - WALL / 2, h / 2, WALL / 2, h / 2),
    )
    return World("room", None, (w, h), walls)


@contextmanager
def running_bridge(**overrides: Any) -> Iterator[tuple[Bridge, zenoh.Session]]:
    """A bridge on a free port in a thread, and a peer session connected to it."""
    port = free_loopback_port()
    config = BridgeConfig(**{"world": room(), "port": port, **overrides})
    conf = zenoh_config(connect=peer_connect(port))
    assert check_network_rule(conf) == []
    with Bridge(config) as bridge:
        bridge.start()
        with zenoh.open(conf) as session:
            yield bridge, session


@dataclass
class Collector:
    """Every decoded sample on one key, with its arrival time."""

    kind: type
    samples: list[tuple[float, Any]] = field(default_factory=list)

    def __call__(self, sample: zenoh.Sample) -> None:
        self.samples.append((time.monotonic(), decode(self.kind, sample.payload.to_bytes())))

    @property
    def messages(self) -> list[Any]:
        return [m for _, m in self.samples]


def collect(session: zenoh.Session, key: str, kind: type) -> Collector:
    collector = Collector(kind)
    session.declare_subscriber(key, collector)  # undeclared with the session
    return collector


class ScriptedRuntime:
    """A sim-time "runtime": answers each scan with wheels stamped with the scan's stamp."""

    def __init__(
        self,
        session: zenoh.Session,
        wheels: tuple[float, float] = (0.0, 0.0),
        *,
        after_goal: bool = False,
    ) -> None:
        self.wheels = wheels
        self.auto = True  # False: only record scans; the test answers by hand
        self.scans: list[Scan] = []
        self.answers = 0
        self.answered: set[float] = set()  # the stamps answered
        # after_goal: zero wheels until a goal_pose arrives, as a real runtime would. The bridge
        # sends the goal before the episode's first scan, so this is free of races.
        self.has_goal = not after_goal
        self._lock = threading.Lock()
        self.cmd = Publisher(session, K.cmd_wheels)
        session.declare_subscriber(K.goal, self._on_goal)
        session.declare_subscriber(K.scan, self._on_scan)

    def _on_goal(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.has_goal = True

    def _on_scan(self, sample: zenoh.Sample) -> None:
        scan = decode(Scan, sample.payload.to_bytes())
        with self._lock:
            self.scans.append(scan)
            if self.auto:
                self.answer(scan.stamp)

    def answer(self, stamp: float, wheels: tuple[float, float] | None = None) -> None:
        left, right = self.wheels if wheels is None else wheels
        if not self.has_goal:
            left, right = 0.0, 0.0
        self.cmd.put(WheelCommand(stamp, left, right))
        self.answers += 1
        self.answered.add(stamp)

    def wait_scans(self, n: int, timeout: float = 10.0) -> None:
        start = len(self.scans)
        assert wait_until(lambda: len(self.scans) >= start + n, timeout), "scans stopped"


def collect_json(session: zenoh.Session, key: str) -> list[bytes]:
    raw: list[bytes] = []
    session.declare_subscriber(key, lambda s: raw.append(s.payload.to_bytes()))
    return raw


def sim_rate(collector: Collector) -> float:
    """A stream's rate on the sim clock (its stamps), which a slow or loaded machine cannot
    change; the wall-clock rate is a benchmark figure (benchmarks/bench_sim.py)."""
    stamps = [m.stamp for m in collector.messages]
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def sim_ahead_of_wall(collector: Collector) -> float:
    """How far the stream's sim time ran ahead of the wall clock over its samples (s)."""
    (t0, first), (t1, last) = collector.samples[0], collector.samples[-1]
    return (last.stamp - first.stamp) - (t1 - t0)


# ----------------------------------------------------------------------------------------------
# Episode protocol payloads (no zenoh)
# ----------------------------------------------------------------------------------------------


def test_protocol_keys_agree_with_the_message_keys() -> None:
    assert ep.sim_keys("robot0").reset == keys("robot0").reset
    assert ep.sim_keys("").status == "sim/status"
    assert ep.sim_keys("fleet/r1").episode == "fleet/r1/sim/episode"


def test_reset_request_parses_and_round_trips() -> None:
    req = ep.ResetRequest.from_json(b'{"start": [1, 2], "goal": [3, 4.5], "world": 12}')
    assert req.start == (1.0, 2.0, 0.0) and req.goal == (3.0, 4.5) and req.world == 12
    assert ep.ResetRequest.from_json(req.to_json()) == req
    assert ep.ResetRequest.from_json(b"") == ep.ResetRequest()
    sampled = ep.ResetRequest.from_json({"band": [1, 2], "seed": 4, "time_limit_s": 9})
    assert sampled.band == (1.0, 2.0) and sampled.seed == 4 and sampled.time_limit_s == 9.0


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"{nope", "not valid JSON"),
        (b"[1, 2]", "must be a JSON object"),
        (b'{"strat": [1, 2]}', "unknown field"),
        (b'{"start": [1, 2]}', "start needs a goal"),
        (b'{"goal": [1]}', "goal must be a list of 2 numbers"),
        (b'{"goal": [1, "a"]}', r"goal\[1\] must be a number"),
        (b'{"goal": [1, true]}', r"goal\[1\] must be a number"),
        (b'{"goal": [1, 2], "band": [1, 2]}', "cannot be combined"),
        (b'{"band": [3, 1]}', "0 <= lo <= hi"),
        (b'{"seed": -1}', "seed must be an integer"),
        (b'{"time_limit_s": 0}', "time_limit_s must be > 0"),
        (b'{"world": ""}', "world must be"),
    ],
)
def test_reset_request_refuses_with_a_clear_message(payload: bytes, message: str) -> None:
    with pytest.raises(ep.ProtocolError, match=message):
        ep.ResetRequest.from_json(payload)


# ----------------------------------------------------------------------------------------------
# Real-time mode
# ----------------------------------------------------------------------------------------------


def test_realtime_publishes_every_sensor_at_its_rate() -> None:
    with running_bridge() as (_, session):
        scans = collect(session, K.scan, Scan)
        images = collect(session, K.image, Image)
        odoms = collect(session, K.odom, Odometry)
        clocks = collect(session, K.clock, Clock)
        diags = collect(session, K.diagnostics, Diagnostics)
        assert wait_until(lambda: scans.samples and images.samples and odoms.samples)
        assert wait_until(lambda: len(scans.samples) > 20 and diags.samples, 15)
    scan, image = scans.messages[-1], images.messages[-1]
    assert len(scan.ranges) == DEFAULT_SPEC.lidar.beams
    assert scan.range_max == pytest.approx(DEFAULT_SPEC.lidar.range_max)
    assert math.isfinite(float(scan.ranges.min()))  # walls all around
    assert image.encoding == "rgb8" and image.data.shape == (128, 128, 3)
    assert odoms.messages[-1].frame_id == "odom"
    # 10 / 5 / 50 / 50 Hz of sim time (odometry on the 240 Hz physics steps nearest 50 Hz),
    # and sim time paced by the wall clock, never ahead of it.
    for c, hz in ((scans, 10.0), (images, 5.0), (odoms, 50.0), (clocks, 50.0)):
        assert sim_rate(c) == pytest.approx(hz, rel=0.05)
        assert sim_ahead_of_wall(c) < 0.5  # (delivery jitter aside)
    # Scans sit on the 0.1 s sim grid; every stream's stamps increase.
    for m in scans.messages:
        assert m.stamp * 10 == pytest.approx(round(m.stamp * 10), abs=1e-6)
    for c in (scans, images, odoms, clocks):
        stamps = [m.stamp for m in c.messages]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    values = diags.messages[-1].status[0].values
    # how near 1 the factor comes, and how often the bridge slips, is the machine's load
    assert values["mode"] == "realtime" and 0 < float(values["real_time_factor"]) < 1.1


def test_realtime_command_drives_forward_then_times_out_to_zero() -> None:
    with running_bridge(cmd_timeout_s=0.3) as (bridge, session):
        odoms = collect(session, K.odom, Odometry)
        assert wait_until(lambda: len(odoms.samples) > 3)
        x0 = odoms.messages[-1].x
        cmd = Publisher(session, K.cmd_wheels)
        sent = 0
        # A 20 Hz command stream (real time: the bridge's timeout is on the wall clock) until
        # the robot has driven 0.15 m at speed.
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not (
            odoms.messages[-1].x - x0 > 0.15 and odoms.messages[-1].vx > 0.25
        ):
            cmd.put(WheelCommand(0.0, 10.0, 10.0))
            sent += 1
            time.sleep(0.05)
        moving = odoms.messages[-1]
        assert moving.x - x0 > 0.15 and moving.vx > 0.25  # 0.35 m/s, straight ahead
        assert abs(moving.y - 1.5) < 0.05
        cmd.put_bytes(b"not a JointState")  # counted and ignored, never a crash
        cmd.put(WheelCommand(0.0, math.nan, 1.0))
        assert wait_until(lambda: bridge.stats.bad_commands == 2, 1.0)
        assert wait_until(lambda: bridge.stats.command_timeouts == 1, 2.0)
        assert wait_until(lambda: abs(odoms.messages[-1].vx) < 0.02, 2.0)
        # Silent for 0.5 s of sim time more: still the one timeout, not one per tick.
        quiet_from = odoms.messages[-1].stamp
        assert wait_until(lambda: odoms.messages[-1].stamp >= quiet_from + 0.5, 5.0)
        assert abs(odoms.messages[-1].vx) < 0.02
        assert bridge.stats.command_timeouts == 1  # one per silence, not one per tick
        # (the first few may go out before the bridge's subscription is known)
        assert sent // 2 + 2 <= bridge.stats.commands_received <= sent + 2


# ----------------------------------------------------------------------------------------------
# Lockstep mode
# ----------------------------------------------------------------------------------------------


def test_lockstep_advances_exactly_one_period_per_answer() -> None:
    with running_bridge(lockstep=True, lockstep_timeout_s=0.3) as (bridge, session):
        odoms = collect(session, K.odom, Odometry)
        clocks = collect(session, K.clock, Clock)
        images = collect(session, K.image, Image)
        runtime = ScriptedRuntime(session, wheels=(8.0, 8.0))
        runtime.wait_scans(3)
        timeouts = bridge.stats.command_timeouts
        runtime.wait_scans(40)
        assert bridge.stats.command_timeouts == timeouts  # every scan answered in time
    stamps = [s.stamp for s in runtime.scans]
    steps = [round((b - a) / PERIOD, 9) for a, b in itertools.pairwise(stamps)]
    assert steps[-30:] == [1.0] * 30
    # odometry and clock come with every step, images with every second, same stamps
    odom_stamps = {m.stamp for m in odoms.messages}
    assert set(stamps[-30:]) <= odom_stamps and set(stamps[-30:]) <= {
        c.stamp for c in clocks.messages
    }
    image_stamps = [m.stamp for m in images.messages]
    assert all(round((b - a) / PERIOD, 9) == 2.0 for a, b in itertools.pairwise(image_stamps))
    # the robot drove forward at 8 rad/s * 0.035 m = 0.28 m/s of sim time
    first, last = odoms.messages[-25], odoms.messages[-1]
    moved, sim_s = last.x - first.x, last.stamp - first.stamp
    assert moved / sim_s == pytest.approx(8.0 * DEFAULT_SPEC.robot.wheel_radius, rel=0.15)


def test_lockstep_waits_for_the_matching_stamp() -> None:
    with running_bridge(lockstep=True, lockstep_timeout_s=1.0) as (bridge, session):
        runtime = ScriptedRuntime(session)
        runtime.wait_scans(2)
        runtime.auto = False

        def holding() -> bool:  # the newest scan is one the runtime holds on to
            with runtime._lock:
                return bool(runtime.scans) and runtime.scans[-1].stamp not in runtime.answered

        assert wait_until(holding, 3.0)
        held = runtime.scans[-1]
        count = len(runtime.scans)
        stale = bridge.stats.stale_commands
        runtime.answer(held.stamp - PERIOD)  # the wrong stamp: ignored
        assert wait_until(lambda: bridge.stats.stale_commands == stale + 1, 1.0)
        assert len(runtime.scans) == count, "the bridge stepped without the answer"
        timeouts = bridge.stats.command_timeouts
        runtime.answer(held.stamp)
        runtime.wait_scans(1, timeout=0.5)
        assert runtime.scans[count].stamp == pytest.approx(held.stamp + PERIOD, abs=1e-9)
        assert bridge.stats.command_timeouts == timeouts
        # The held answer was the awaited one: had the wrong stamp stepped, it would be stale.
        assert bridge.stats.stale_commands == stale + 1


def test_lockstep_times_out_to_zero_wheels_without_an_answer() -> None:
    with running_bridge(lockstep=True, lockstep_timeout_s=0.25) as (bridge, session):
        odoms = collect(session, K.odom, Odometry)
        runtime = ScriptedRuntime(session, wheels=(SPEED, SPEED))
        runtime.wait_scans(5)
        runtime.auto = False  # the runtime goes silent
        timeouts = bridge.stats.command_timeouts
        t0 = time.monotonic()
        runtime.wait_scans(3, timeout=3.0)
        elapsed = time.monotonic() - t0
        assert bridge.stats.command_timeouts >= timeouts + 2
        assert elapsed > 0.4  # each of those steps waited out its 0.25 s
        last = runtime.scans[-1].stamp
        # after a timed-out step the wheels are zero: the robot has stopped
        assert wait_until(lambda: odoms.messages[-1].stamp >= last)
        assert abs(odoms.messages[-1].vx) < 0.05


def test_lockstep_is_deterministic() -> None:
    """Two bridges, the same scripted answers: the same trajectory, bit for bit."""

    def drive() -> list[tuple[float, float, float]]:
        with running_bridge(lockstep=True) as (_, session):
            odoms = collect(session, K.odom, Odometry)
            # Same answer to every scan, so the motion after the reset depends only on the sim
            # timeline: waiting for the goal_pose instead races it against the scan on another
            # subscriber thread (seen once in CI as a one-step offset).
            runtime = ScriptedRuntime(session, wheels=(SPEED, 0.6 * SPEED))
            runtime.wait_scans(2)
            reply = ep.reset_episode(session, ep.ResetRequest(start=(1.0, 1.0, 0.3), goal=(4, 2)))
            assert wait_until(lambda: len([s for s in runtime.scans if s.stamp > reply.stamp]) > 20)
            return [
                (m.x, m.y, m.yaw)
                for m in odoms.messages
                if reply.stamp <= m.stamp < reply.stamp + 1.95
            ]

    first, second = drive(), drive()
    assert len(first) == 20 and first == second


# ----------------------------------------------------------------------------------------------
# Episodes
# ----------------------------------------------------------------------------------------------


def test_reset_with_start_and_goal_and_status() -> None:
    with running_bridge(lockstep=True) as (_, session):
        goals = collect(session, K.goal, GoalPose)
        raw = collect_json(session, ep.sim_keys().episode)
        ScriptedRuntime(session)
        idle = ep.episode_status(session)
        assert idle.state is ep.EpisodeState.IDLE and idle.episode == 0
        reply = ep.reset_episode(
            session, ep.ResetRequest(start=(1.0, 1.0, 0.5), goal=(4.0, 2.0), time_limit_s=30)
        )
        assert reply.episode == 1 and reply.world == "room"
        assert reply.start == (1.0, 1.0, 0.5) and reply.goal == (4.0, 2.0)
        assert reply.euclidean_m == pytest.approx(math.hypot(3, 1))
        assert reply.geodesic_m == pytest.approx(math.hypot(3, 1), rel=0.05)
        assert reply.time_limit_s == 30 and reply.stamp > idle.sim_time_s
        status = ep.episode_status(session)
        assert status.state is ep.EpisodeState.RUNNING and status.episode == 1
        assert status.mode is ep.BridgeMode.LOCKSTEP and status.goal == (4.0, 2.0)
        assert status.pose[0] == pytest.approx(1.0, abs=0.02)
        assert status.pose[2] == pytest.approx(0.5, abs=0.02)
        assert wait_until(lambda: bool(goals.messages))
        goal = goals.messages[0]
        # In lockstep the goal goes out one period before the episode's clock starts.
        assert (goal.x, goal.y) == (4.0, 2.0)
        assert goal.stamp == pytest.approx(reply.stamp - 0.1, abs=1e-9)
        assert wait_until(lambda: bool(raw))
        started = ep.EpisodeStatus.from_json(raw[0])
        assert started.episode == 1 and started.state is ep.EpisodeState.RUNNING


def test_reset_samples_a_task_from_a_band_reproducibly() -> None:
    with running_bridge(lockstep=True) as (_, session):
        ScriptedRuntime(session)
        first = ep.reset_episode(session, ep.ResetRequest(band=(1.5, 2.5), seed=7))
        second = ep.reset_episode(session, ep.ResetRequest(band=(1.5, 2.5), seed=7))
        other = ep.reset_episode(session, ep.ResetRequest(band=(1.5, 2.5), seed=8))
        assert 1.5 <= first.euclidean_m <= 2.5
        assert (first.start, first.goal) == (second.start, second.goal)
        assert (first.start, first.goal) != (other.start, other.goal)
        assert second.episode == first.episode + 1 and second.stamp > first.stamp
        status = ep.episode_status(session)
        assert status.pose[0] == pytest.approx(other.start[0], abs=0.02)


def test_goal_only_reset_starts_where_the_robot_stands() -> None:
    with running_bridge(lockstep=True) as (_, session):
        ScriptedRuntime(session)
        here = ep.episode_status(session).pose
        reply = ep.reset_episode(session, ep.ResetRequest(goal=(1.0, 1.0)))
        assert reply.start == pytest.approx(here, abs=0.01)
        assert reply.goal == (1.0, 1.0) and reply.geodesic_m is not None


def test_reset_reloads_another_world_and_keeps_the_clock_going() -> None:
    with running_bridge(lockstep=True) as (bridge, session):
        ScriptedRuntime(session)
        before = ep.episode_status(session)
        reply = ep.reset_episode(session, ep.ResetRequest(world="test-b", band=(3, 5), seed=1))
        assert reply.world == "test-b" and bridge.world.name == "test-b"
        assert reply.stamp > before.sim_time_s
        assert ep.episode_status(session).world == "test-b"


MALFORMED = [
    (ep.sim_keys().reset, b"{not json", "not valid JSON"),
    (ep.sim_keys().reset, b'"text"', "must be a JSON object"),
    (ep.sim_keys().reset, b'{"strat": [1, 2]}', "unknown field"),
    (ep.sim_keys().reset, b'{"start": [0.05, 1.5], "goal": [2, 2]}', "not in the robot's free"),
    (ep.sim_keys().reset, b'{"goal": [20, 2]}', "outside world"),
    (ep.sim_keys().reset, b'{"band": [30, 40]}', "cannot fill band"),
    (ep.sim_keys().reset, b'{"world": "no-such-world"}', "unknown world"),
    (ep.sim_keys().status, b"\xff\xfe garbage", "not valid JSON"),
    (ep.sim_keys().status, b'{"episode": 3}', "takes no fields"),
]


def test_malformed_queries_get_error_replies() -> None:
    with running_bridge(lockstep=True, lockstep_timeout_s=0.2) as (_, session):
        for key, payload, message in MALFORMED:
            with pytest.raises(ep.EpisodeQueryError, match=message):
                ep.query(session, key, payload, timeout_s=10.0)
        status = ep.episode_status(session)  # still alive, nothing changed
        assert status.episode == 0 and status.world == "room"
        assert status.state is ep.EpisodeState.IDLE


def test_collision_ends_the_episode_and_stops_the_robot() -> None:
    with running_bridge(lockstep=True) as (bridge, session):
        odoms = collect(session, K.odom, Odometry)
        raw = collect_json(session, ep.sim_keys().episode)
        runtime = ScriptedRuntime(session, wheels=(SPEED, SPEED))
        # facing the east wall, 0.42 m of free floor between the robot and its face
        ep.reset_episode(session, ep.ResetRequest(start=(4.3, 1.5, 0.0), goal=(1.0, 1.5)))
        assert wait_until(lambda: ep.episode_status(session).state.terminal, 10.0)
        status = ep.episode_status(session)
        assert status.state is ep.EpisodeState.COLLISION and status.collisions == 1
        assert 0.3 < status.path_length_m < 0.8 and status.pose[0] > 4.5
        runtime.wait_scans(5)  # still commanding full speed: ignored after the ending
        assert abs(odoms.messages[-1].vx) < 0.05
        assert ep.episode_status(session).pose[0] == pytest.approx(status.pose[0], abs=0.01)
        ended = ep.EpisodeStatus.from_json(raw[-1])
        assert ended.state is ep.EpisodeState.COLLISION
        assert bridge.stats.collisions >= 1


def test_arrival_and_timeout_end_episodes() -> None:
    with running_bridge(lockstep=True) as (_, session):
        runtime = ScriptedRuntime(session, wheels=(SPEED, SPEED))
        ep.reset_episode(session, ep.ResetRequest(start=(1.0, 1.5, 0.0), goal=(2.0, 1.5)))
        assert wait_until(lambda: ep.episode_status(session).state.terminal, 10.0)
        arrived = ep.episode_status(session)
        assert arrived.state is ep.EpisodeState.ARRIVED
        assert arrived.distance_to_goal_m <= DEFAULT_SPEC.control.goal_radius
        # 0.7 m at 0.5 m/s, after spinning the wheels up
        assert 1.3 < arrived.time_s < 2.0 and arrived.path_length_m == pytest.approx(0.7, abs=0.05)
        runtime.wheels = (0.0, 0.0)
        ep.reset_episode(
            session, ep.ResetRequest(start=(1.0, 1.5, 0.0), goal=(3.0, 1.5), time_limit_s=0.5)
        )
        assert wait_until(lambda: ep.episode_status(session).state.terminal, 10.0)
        timed_out = ep.episode_status(session)
        assert timed_out.state is ep.EpisodeState.TIMEOUT
        assert timed_out.time_s == pytest.approx(0.5, abs=0.01)


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------


def test_cli_usage_errors_return_2(capsys: pytest.CaptureFixture[str]) -> None:
    from sim_bridge.bridge.cli import main

    assert main([]) == 2
    assert main(["--world", "test-a", "--start", "1,2,0"]) == 2
    assert main(["--world", "test-a", "--goal", "1"]) == 2
    assert "pew-nav sim: error:" in capsys.readouterr().err
    assert main(["--world", "no-such-world"]) == 1


def test_cli_runs_until_sigterm_and_stops_the_robot() -> None:
    port = free_loopback_port()
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    cmd = [
        sys.executable,
        "-m",
        "pew_runtime.cli.dispatch",
        "sim",
        "--seed",
        "1234",
        "--port",
        str(port),
    ]
    with Launcher() as launcher:
        proc = launcher.start("pew-nav sim", cmd, cwd=root, env=env)
        with zenoh.open(zenoh_config(connect=peer_connect(port))) as session:
            scans = collect(session, K.scan, Scan)
            odoms = collect(session, K.odom, Odometry)
            launcher.wait_for(lambda: len(scans.samples) >= 3, "no scans from pew-nav sim", 30.0)
            status = ep.episode_status(session)
            assert status.world == "seed-1234" and status.mode is ep.BridgeMode.REALTIME
            assert launcher.stop(proc, timeout_s=15) == 0  # SIGTERM
            assert abs(odoms.messages[-1].vx) < 0.02
        assert "listening on tcp/127.0.0.1:" in proc.output()


def test_sensor_grids_start_at_the_episodes_first_instant() -> None:
    """``Schedule.restart`` puts the grid's origin at the episode's start: which steps carry a
    camera frame is then the same in every run of an episode, whatever the bridge's clock
    read at the reset (the 5 Hz camera used to be phased to absolute sim time)."""
    from sim_bridge.bridge.config import Schedule

    def due_steps(start_step: int) -> list[int]:
        camera = Schedule(0.2)
        for k in range(start_step):  # the bridge idling before the reset, 0.1 s steps
            camera.due(k * 0.1)
        camera.restart(start_step * 0.1)
        return [k for k in range(8) if camera.due((start_step + k) * 0.1)]

    assert due_steps(0) == due_steps(3) == due_steps(4) == [0, 2, 4, 6]

"""The pybullet robot on zenoh: what a real robot publishes, plus episodes for evaluation.

Protocol: ``docs/bridge.md`` (topics, rates, the lockstep contract, the episode queryables).

Threading: one *sim thread* owns the physics, the episode and every publication. Zenoh
callbacks never touch any of it; they only drop decoded commands and raw queries into an
:class:`_Inbox` and wake the sim thread, so a callback never blocks zenoh and pybullet is only
ever called from one thread. Queries are therefore answered between physics steps, at most one
1/120 s step late in real-time mode and at once while lockstep waits for a command.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zenoh

from pew_runtime.messages import (
    Clock,
    DecodeError,
    DiagnosticLevel,
    Diagnostics,
    DiagnosticStatus,
    GoalPose,
    Image,
    Odometry,
    Scan,
    WheelCommand,
    decode,
    keys,
    wire_stamp,
)
from pew_runtime.spec import DEFAULT_SPEC, Spec
from pew_runtime.transport import BRIDGE_PORT, Publisher, bridge_listen, open_session, zenoh_config
from sim_bridge.episode_protocol import (
    DEFAULT_BAND,
    DEFAULT_TIME_LIMIT_S,
    BridgeMode,
    EpisodeState,
    EpisodeStatus,
    ProtocolError,
    ResetReply,
    ResetRequest,
    error_payload,
    parse_status_request,
    sim_keys,
)
from sim_bridge.floorplan import World
from sim_bridge.sim import PybulletSim
from sim_bridge.world import WorldMap, load_world, sample_start_goal
from sim_bridge.world_access import network_world

# Falling further behind the wall-clock schedule than this means the machine cannot keep up
# (or a world reload blocked the loop): re-anchor instead of racing through a backlog of steps,
# which would publish a burst of stale-in-wall-time sensor data.
MAX_LAG_S = 0.25
# Longest single wait in the loops, so a stop request set from a signal handler (which only
# flips a flag, see Bridge.request_stop) is noticed promptly.
_WAIT_SLICE_S = 0.05
_EPS = 1e-6  # s; sim times are sums of 1/120 s steps and carry float fuzz


PHYSICS = ("pybullet", "kinematic")


@dataclass(frozen=True)
class BridgeConfig:
    """Everything ``pew-nav sim`` can set. ``world`` may also be a :class:`World` (tests)."""

    world: str | int | World = "test-a"
    ns: str = "robot0"
    port: int = BRIDGE_PORT
    zenoh_config_file: str | None = None
    lockstep: bool = False
    gui: bool = False
    start: tuple[float, float, float] | None = None  # with goal: an episode from launch
    goal: tuple[float, float] | None = None
    time_limit_s: float = DEFAULT_TIME_LIMIT_S
    cmd_timeout_s: float = 0.5  # real-time mode: wall seconds without a command -> zero
    lockstep_timeout_s: float = 1.0  # lockstep: wall seconds to wait for the answer
    odom_rate_hz: float = 50.0
    odom_noise: float = 0.0
    seed: int = 0  # odometry noise
    diagnostics_period_s: float = 1.0  # wall
    goal_repeat_s: float = 1.0  # sim; re-send goal_pose for late joiners
    # "pybullet": dynamics, rayTestBatch lidar, contact points (the robot stand-in).
    # "kinematic": the training env's arc kinematics, grid lidar and disc-vs-cells collision
    # (sim_bridge.kinematic_sim), camera still rendered by pybullet: for evaluation that must
    # reproduce the in-process numbers.
    physics: str = "pybullet"
    # Lockstep only: publish the camera every control period instead of at the camera rate,
    # so a runtime deciding the moment a subgoal ends sees the image of that very step.
    camera_every_step: bool = False
    # Directories whose ROS map files a sim/reset may name (--maps); none: no map files over
    # the network, only test worlds and seeds (sim_bridge.world_access).
    maps: tuple[str, ...] = ()
    spec: Spec = DEFAULT_SPEC

    def __post_init__(self) -> None:
        if self.physics not in PHYSICS:
            raise ValueError(f"physics must be one of {', '.join(PHYSICS)}, got {self.physics!r}")
        for name in ("time_limit_s", "cmd_timeout_s", "lockstep_timeout_s", "odom_rate_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.start is not None and self.goal is None:
            raise ValueError("start needs a goal")
        object.__setattr__(self, "maps", tuple(str(d) for d in self.maps))
        for directory in self.maps:
            if not Path(directory).is_dir():
                raise ValueError(f"--maps {directory}: not a directory")

    @property
    def mode(self) -> BridgeMode:
        return BridgeMode.LOCKSTEP if self.lockstep else BridgeMode.REALTIME


@dataclass
class BridgeStats:
    """Counters since the bridge started (diagnostics report them; tests read them)."""

    commands_received: int = 0
    bad_commands: int = 0  # undecodable or non-finite
    stale_commands: int = 0  # lockstep: stamp did not match the awaited scan
    command_timeouts: int = 0
    collisions: int = 0
    slips: int = 0  # real-time mode: re-anchored after falling behind
    steps: int = 0  # physics steps
    periods: int = 0  # lockstep control periods
    scans_sent: int = 0
    images_sent: int = 0
    odoms_sent: int = 0
    max_late_s: float = 0.0  # real-time mode: worst tick lateness in the current window


@dataclass
class _Episode:
    id: int = 0
    state: EpisodeState = EpisodeState.IDLE
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal: tuple[float, float] | None = None
    start_time: float = 0.0
    end_time: float | None = None
    time_limit_s: float = DEFAULT_TIME_LIMIT_S
    path_length_m: float = 0.0
    collisions: int = 0

    def advance(
        self,
        moved_m: float,
        distance_to_goal_m: float,
        colliding: bool,
        contact_began: bool,
        now: float,
        goal_radius: float,
    ) -> tuple[bool, bool]:
        """Book one physics step; (a collision was counted, the episode ended now)."""
        if self.state is EpisodeState.IDLE:
            # Nothing ends before the first episode, but a contact is still a collision.
            self.collisions += int(contact_began)
            return contact_began, False
        if self.state.terminal:
            return False, False  # resting where it ended; nothing more to count
        self.path_length_m += moved_m
        if colliding:  # any contact ends the episode, even one it started in
            self.collisions += 1
            return True, self._end(EpisodeState.COLLISION, now)
        if distance_to_goal_m <= goal_radius:
            return False, self._end(EpisodeState.ARRIVED, now)
        if now - self.start_time >= self.time_limit_s - _EPS:
            return False, self._end(EpisodeState.TIMEOUT, now)
        return False, False

    def _end(self, state: EpisodeState, now: float) -> bool:
        self.state, self.end_time = state, now
        return True


@dataclass
class _Schedule:
    """Deadlines on a sim-time grid ``k * period``; a missed deadline is skipped, not queued."""

    period: float
    next_due: float = 0.0

    def align(self, now: float) -> None:
        self.next_due = math.ceil((now - _EPS) / self.period) * self.period

    def due(self, now: float) -> bool:
        if now + _EPS < self.next_due:
            return False
        self.next_due = (math.floor((now + _EPS) / self.period) + 1) * self.period
        return True


@dataclass
class _Inbox:
    """What zenoh callbacks hand to the sim thread: decoded commands and pending queries."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    commands: deque[WheelCommand] = field(default_factory=lambda: deque(maxlen=64))
    queries: deque[tuple[str, zenoh.Query]] = field(default_factory=deque)
    bad_commands: int = 0
    commands_received: int = 0

    def put_command(self, payload: bytes) -> None:
        try:
            cmd = decode(WheelCommand, payload)
        except DecodeError:
            cmd = None
        with self.cond:
            self.commands_received += 1
            if cmd is None or not (math.isfinite(cmd.left) and math.isfinite(cmd.right)):
                self.bad_commands += 1
            else:
                self.commands.append(cmd)
            self.cond.notify_all()

    def put_query(self, kind: str, query: zenoh.Query) -> None:
        with self.cond:
            self.queries.append((kind, query))
            self.cond.notify_all()

    def take(self) -> tuple[list[WheelCommand], list[tuple[str, zenoh.Query]]]:
        with self.cond:
            commands, queries = list(self.commands), list(self.queries)
            self.commands.clear()
            self.queries.clear()
            return commands, queries

    def wait(self, timeout: float) -> None:
        """Until something arrives, a notify, or ``timeout`` (capped, see _WAIT_SLICE_S)."""
        with self.cond:
            if not self.commands and not self.queries:
                self.cond.wait(min(max(timeout, 0.0), _WAIT_SLICE_S))


def home_pose(world_map: WorldMap) -> tuple[float, float, float]:
    """The free cell farthest from any obstacle, facing +x: a safe place to stand when idle."""
    clearance = np.where(world_map.free, world_map.clearance, -1.0)
    row, col = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    if clearance[row, col] < 0:
        raise ValueError(f"world {world_map.name!r} has no free space for the robot")
    x, y = world_map.cell_center((int(row), int(col)))
    return float(x), float(y), 0.0


def _world_key(world: str | int) -> str:
    """The name ``load_world`` would give, without loading when it can be told from the text."""
    text = str(world).strip()
    return f"seed-{text}" if text.isdigit() else text


@dataclass(frozen=True)
class EpisodePlan:
    """Where an episode starts and where it must get to."""

    start: tuple[float, float, float]
    goal: tuple[float, float]
    euclidean_m: float
    geodesic_m: float | None  # None: unreachable


def plan_task(
    request: ResetRequest,
    world_map: WorldMap,
    here: tuple[float, float, float],
    episode_id: int,
) -> EpisodePlan:
    """The task a reset asks for, or ValueError saying why it cannot be had.

    ``here`` is where a goal-only request starts (the robot's pose, or the home pose of a world
    being loaded); ``episode_id`` seeds the sampler when the request gives no seed.
    """
    if request.goal is None:
        band = request.band or DEFAULT_BAND
        seed = episode_id if request.seed is None else request.seed
        sampled = sample_start_goal(world_map, np.random.default_rng(seed), band)[0]
        start = (*sampled.start, sampled.yaw)
        return EpisodePlan(start, sampled.goal, sampled.euclidean, sampled.geodesic)
    start = here if request.start is None else request.start
    goal = request.goal
    if not world_map.is_free(start[:2]):
        raise ValueError(
            f"start ({start[0]:g}, {start[1]:g}) is not in the robot's free space of "
            f"world {world_map.name!r}"
        )
    if world_map.cell(goal) is None:
        raise ValueError(f"goal ({goal[0]:g}, {goal[1]:g}) is outside world {world_map.name!r}")
    geodesic = world_map.geodesic(start[:2], goal)
    euclidean = math.hypot(goal[0] - start[0], goal[1] - start[1])
    return EpisodePlan(start, goal, euclidean, geodesic if math.isfinite(geodesic) else None)


class Bridge:
    """The simulated robot. ``with Bridge(cfg) as b: b.run()`` (or ``b.start()`` for a thread).

    Entering opens the zenoh session and declares every key; leaving stops the loop, zeroes the
    wheels, sends a last odometry and diagnostics, and closes the session and the physics.
    """

    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self.spec = config.spec
        self.keys = keys(config.ns)
        self.sim_keys = sim_keys(config.ns)
        self.stats = BridgeStats()
        self._inbox = _Inbox()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._stack = contextlib.ExitStack()
        self._session: zenoh.Session | None = None
        self._opened = False  # every publisher declared (so the shutdown path may publish)
        self._clock_offset = 0.0  # sim time carried over world reloads, so /clock never rewinds
        self.sim: Any = None  # PybulletSim, or a KinematicSim (the same interface)
        world = config.world if isinstance(config.world, World) else load_world(config.world)
        self._install_world(world)
        self.episode = _Episode(time_limit_s=config.time_limit_s)
        self._was_colliding = False
        self._last_command_wall: float | None = None  # None: no command since the last zeroing
        self._period = self.spec.control.ll_period_s
        self._steps_per_period = max(1, round(self._period / self.sim.time_step))
        self._scans = _Schedule(1.0 / self.spec.lidar.rate_hz)
        self._images = _Schedule(1.0 / self.spec.camera.rate_hz)
        self._odoms = _Schedule(1.0 / config.odom_rate_hz)
        self._goals = _Schedule(config.goal_repeat_s)
        self._reanchor = True
        self._diag_wall = time.monotonic()
        self._diag_mark = (self.now, self.stats.steps, self.stats.periods, 0)
        if config.goal is not None:
            # Validate the launch task now, so the CLI fails before opening any session.
            self._launch = ResetRequest(start=config.start, goal=config.goal)
            plan_task(self._launch, self.world_map, self.sim.pose(), episode_id=1)
        else:
            self._launch = None

    # ------------------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Bridge:
        try:
            self._open()
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._close()

    def _open(self) -> None:
        cfg = self.config
        conf = zenoh_config(
            listen=bridge_listen(cfg.port), connect=[], config_file=cfg.zenoh_config_file
        )
        self._session = self._stack.enter_context(open_session(conf))
        # Lockstep must lose nothing (a dropped scan would cost a 1 s timeout and break
        # determinism), so its sensors block; a real-time robot drops instead of stalling.
        congestion = zenoh.CongestionControl.BLOCK if cfg.lockstep else zenoh.CongestionControl.DROP
        sensor = {"congestion_control": congestion}
        k = self.keys
        self._pub_scan = self._publisher(k.scan, **sensor)
        self._pub_image = self._publisher(k.image, **sensor)
        self._pub_odom = self._publisher(k.odom, **sensor)
        self._pub_clock = self._publisher(k.clock, **sensor)
        self._pub_goal = self._publisher(k.goal, congestion_control=zenoh.CongestionControl.BLOCK)
        self._pub_diag = self._publisher(k.diagnostics)
        self._pub_episode = self._session.declare_publisher(
            self.sim_keys.episode,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._stack.callback(self._pub_episode.undeclare)
        inbox = self._inbox
        self._declare(
            self._session.declare_subscriber(
                k.cmd_wheels, lambda s: inbox.put_command(s.payload.to_bytes())
            )
        )
        for kind, key in (("reset", self.sim_keys.reset), ("status", self.sim_keys.status)):
            self._declare(
                self._session.declare_queryable(key, lambda q, kind=kind: inbox.put_query(kind, q))
            )
        self._opened = True
        if self._launch is not None:
            self._start_episode(self._launch)

    def _publisher(self, key: str, **kwargs: Any) -> Publisher:
        assert self._session is not None
        return self._stack.enter_context(Publisher(self._session, key, **kwargs))

    def _declare(self, entity: Any) -> None:
        self._stack.callback(entity.undeclare)

    def _close(self) -> None:
        self.stop()
        if self.sim is not None:
            self.sim.set_wheel_speeds(0.0, 0.0)
            if self._opened:
                # The last word on the wire: a stopped robot and its final counters.
                with contextlib.suppress(zenoh.ZError):
                    self._publish_odom(self.stamp())
                    self._publish_diagnostics()
        self._opened = False
        self._stack.close()
        self._session = None
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def start(self) -> None:
        """Run the loop in a background thread (tests, benchmarks)."""
        if self._thread is not None:
            raise RuntimeError("bridge already started")
        self._thread = threading.Thread(target=self.run, name="sim-bridge", daemon=True)
        self._thread.start()

    def request_stop(self) -> None:
        """Ask the loop to end. Only flips a flag, so it is safe in a signal handler."""
        self._stop = True

    def stop(self) -> None:
        """Stop the loop and wait for it (when it runs in a thread)."""
        self._stop = True
        with self._inbox.cond:
            self._inbox.cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)
            self._thread = None

    def run(self) -> None:
        """The sim loop, until :meth:`stop`; the wheels are zeroed on every way out."""
        if self._session is None:
            raise RuntimeError("enter the bridge (with Bridge(...) as b) before running it")
        try:
            if self.config.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            if self.sim is not None:
                self.sim.set_wheel_speeds(0.0, 0.0)

    # ------------------------------------------------------------------------------ clock
    @property
    def now(self) -> float:
        """Bridge sim time: monotonic over resets and world reloads."""
        assert self.sim is not None
        return self._clock_offset + self.sim.time

    def stamp(self) -> float:
        """``now`` as receivers will decode it (so echoed stamps compare equal)."""
        return wire_stamp(self.now)

    # ------------------------------------------------------------------------------ loops
    def _run_realtime(self) -> None:
        assert self.sim is not None
        dt = self.sim.time_step
        anchor_wall, anchor_sim = time.monotonic(), self.now
        while not self._stop:
            if self._reanchor:
                anchor_wall, anchor_sim, self._reanchor = time.monotonic(), self.now, False
            self._publish_due()
            deadline = anchor_wall + (self.now + dt - anchor_sim)
            self._sleep_until(deadline)
            if self._stop or self._reanchor:
                continue  # a reset moved the clock: re-anchor before stepping on
            late = time.monotonic() - deadline
            self.stats.max_late_s = max(self.stats.max_late_s, late)
            if late > MAX_LAG_S:
                self.stats.slips += 1
                self._reanchor = True
            self._check_command_timeout()
            self._physics_step()
            self._maybe_diagnostics()

    def _sleep_until(self, deadline: float) -> None:
        while not self._stop:
            self._service_inbox()
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._reanchor:
                return
            self._inbox.wait(remaining)

    def _run_lockstep(self) -> None:
        while not self._stop:
            self._service_inbox()
            stamp = self._publish_due(force_scan=True)
            answered, command = self._await_answer(stamp)
            if not answered:
                continue  # stopped, or a reset voided this scan: publish the new state
            self._apply(command)
            for _ in range(self._steps_per_period):
                self._physics_step()
            self.stats.periods += 1
            self._maybe_diagnostics()

    def _await_answer(self, stamp: float) -> tuple[bool, WheelCommand | None]:
        """(True, command) for the answer to ``stamp``, (True, None) on timeout (counted),
        (False, None) when stopped or when a reset voided the scan."""
        deadline = time.monotonic() + self.config.lockstep_timeout_s
        episode_id = self.episode.id
        while not self._stop:
            commands, queries = self._inbox.take()
            self._sync_inbox_counters()
            answer = None
            for cmd in commands:
                if answer is None and cmd.stamp == stamp:
                    answer = cmd
                else:
                    self.stats.stale_commands += 1
            self._answer_queries(queries)
            if self.episode.id != episode_id:
                return False, None
            if answer is not None:
                return True, answer
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.stats.command_timeouts += 1
                return True, None
            self._inbox.wait(remaining)
        return False, None

    # ------------------------------------------------------------------------------ inbox
    def _sync_inbox_counters(self) -> None:
        self.stats.commands_received = self._inbox.commands_received
        self.stats.bad_commands = self._inbox.bad_commands

    def _service_inbox(self) -> None:
        """Real-time mode applies the newest command; lockstep leaves commands for the wait."""
        if self.config.lockstep:
            with self._inbox.cond:
                queries = list(self._inbox.queries)
                self._inbox.queries.clear()
            self._answer_queries(queries)
            return
        commands, queries = self._inbox.take()
        self._sync_inbox_counters()
        if commands:
            self._apply(commands[-1])
            if not self.episode.state.terminal:  # ignored commands cannot time out either
                self._last_command_wall = time.monotonic()
        self._answer_queries(queries)

    def _apply(self, command: WheelCommand | None) -> None:
        assert self.sim is not None
        if command is None or self.episode.state.terminal:
            self.sim.set_wheel_speeds(0.0, 0.0)  # an ended episode holds the robot still
        else:
            self.sim.set_wheel_speeds(command.left, command.right)

    def _check_command_timeout(self) -> None:
        last = self._last_command_wall
        if last is not None and time.monotonic() - last > self.config.cmd_timeout_s:
            assert self.sim is not None
            self.sim.set_wheel_speeds(0.0, 0.0)
            self.stats.command_timeouts += 1
            self._last_command_wall = None  # one timeout per silence, not one per tick

    # ------------------------------------------------------------------------------ physics
    def _physics_step(self) -> None:
        assert self.sim is not None
        before = self.sim.pose()
        self.sim.step(self.sim.time_step)
        self.stats.steps += 1
        self._track_episode(before)

    def _track_episode(self, before: tuple[float, float, float]) -> None:
        assert self.sim is not None
        colliding = self.sim.in_collision()
        contact_began = colliding and not self._was_colliding
        self._was_colliding = colliding
        x, y, _ = self.sim.pose()
        goal = self.episode.goal
        counted, ended = self.episode.advance(
            moved_m=math.hypot(x - before[0], y - before[1]),
            distance_to_goal_m=math.inf if goal is None else math.hypot(x - goal[0], y - goal[1]),
            colliding=colliding,
            contact_began=contact_began,
            now=self.now,
            goal_radius=self.spec.control.goal_radius,
        )
        self.stats.collisions += int(counted)
        if ended:
            self._on_episode_end()

    def _on_episode_end(self) -> None:
        assert self.sim is not None
        self.sim.set_wheel_speeds(0.0, 0.0)
        self._last_command_wall = None
        self._pub_episode.put(self.status().to_json())

    # ------------------------------------------------------------------------------ publishing
    def _publish_due(self, *, force_scan: bool = False) -> float:
        """Publish every sensor due now, the scan last (docs/bridge.md: order); the stamp."""
        now, stamp = self.now, self.stamp()
        odom_due, image_due = self._odoms.due(now), self._images.due(now)
        image_due = image_due or (force_scan and self.config.camera_every_step)
        scan_due = self._scans.due(now) or force_scan
        if odom_due or scan_due:
            self._pub_clock.put(Clock(stamp))
            self._publish_odom(stamp)
        if image_due:
            assert self.sim is not None
            self._pub_image.put(Image(stamp, self.sim.camera()))
            self.stats.images_sent += 1
        if self.episode.state is EpisodeState.RUNNING and self._goals.due(now):
            self._publish_goal()
        if scan_due:
            assert self.sim is not None
            self._pub_scan.put(Scan.for_spec(stamp, self.sim.scan(), self.spec))
            self.stats.scans_sent += 1
        return stamp

    def _publish_odom(self, stamp: float) -> None:
        assert self.sim is not None
        o = self.sim.odometry()
        self._pub_odom.put(Odometry(stamp, o.x, o.y, o.yaw, o.vx, o.vy, o.wz))
        self.stats.odoms_sent += 1

    def _publish_goal(self) -> None:
        ep = self.episode
        assert ep.goal is not None
        # The episode's start stamp every time: same stamp and position = the same goal.
        self._pub_goal.put(GoalPose(wire_stamp(ep.start_time), ep.goal[0], ep.goal[1]))

    def _maybe_diagnostics(self) -> None:
        if time.monotonic() - self._diag_wall >= self.config.diagnostics_period_s:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        wall = time.monotonic()
        s, ep = self.stats, self.episode
        sim0, steps0, periods0, timeouts0 = self._diag_mark
        elapsed = max(wall - self._diag_wall, 1e-9)
        rtf = (self.now - sim0) / elapsed
        window_timeouts = s.command_timeouts - timeouts0
        slow = not self.config.lockstep and rtf < 0.9
        level = DiagnosticLevel.WARN if slow or window_timeouts else DiagnosticLevel.OK
        message = "slower than real time" if slow else "command timeouts" if window_timeouts else ""
        values: dict[str, Any] = {
            "mode": self.config.mode.value,
            "physics": self.config.physics,
            "world": self.world.name,
            "episode": ep.id,
            "state": ep.state.value,
            "sim_time_s": f"{self.now:.3f}",
            "real_time_factor": f"{rtf:.3f}",
            "steps_per_s": f"{(s.steps - steps0) / elapsed:.1f}",
            "control_periods_per_s": f"{(s.periods - periods0) / elapsed:.1f}",
            "max_late_ms": f"{s.max_late_s * 1e3:.2f}",
        }
        for name in (
            "commands_received",
            "bad_commands",
            "stale_commands",
            "command_timeouts",
            "collisions",
            "slips",
            "scans_sent",
            "images_sent",
            "odoms_sent",
        ):
            values[name] = getattr(s, name)
        status = DiagnosticStatus(
            "sim_bridge", level, message, hardware_id=self.config.ns or "robot", values=values
        )
        self._pub_diag.put(Diagnostics(self.stamp(), [status]))
        self._diag_wall = wall
        self._diag_mark = (self.now, s.steps, s.periods, s.command_timeouts)
        s.max_late_s = 0.0

    # ------------------------------------------------------------------------------ episodes
    def status(self) -> EpisodeStatus:
        """The episode as ``sim/status`` reports it (call from the sim thread)."""
        assert self.sim is not None
        ep = self.episode
        pose = self.sim.pose()
        distance = (
            None if ep.goal is None else math.hypot(pose[0] - ep.goal[0], pose[1] - ep.goal[1])
        )
        end = self.now if ep.end_time is None else ep.end_time
        return EpisodeStatus(
            episode=ep.id,
            state=ep.state,
            world=self.world.name,
            mode=self.config.mode,
            sim_time_s=self.now,
            time_s=0.0 if ep.id == 0 else end - ep.start_time,
            time_limit_s=ep.time_limit_s,
            path_length_m=ep.path_length_m,
            pose=pose,
            goal=ep.goal,
            distance_to_goal_m=distance,
            collisions=ep.collisions,
        )

    def _answer_queries(self, queries: list[tuple[str, zenoh.Query]]) -> None:
        for kind, query in queries:
            self._answer(kind, query)

    def _answer(self, kind: str, query: zenoh.Query) -> None:
        payload = b"" if query.payload is None else query.payload.to_bytes()
        try:
            if kind == "reset":
                body = self._start_episode(ResetRequest.from_json(payload)).to_json()
            else:
                parse_status_request(payload)
                body = self.status().to_json()
        except (ProtocolError, ValueError, OSError) as exc:
            self._reply_error(query, str(exc))
        except Exception as exc:  # a bug must cost one query, never the robot
            traceback.print_exc(file=sys.stderr)
            self._reply_error(query, f"internal error: {type(exc).__name__}: {exc}")
        else:
            query.reply(query.key_expr, body, encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            query.drop()  # finalise now, so the client's get() returns without its timeout

    @staticmethod
    def _reply_error(query: zenoh.Query, message: str) -> None:
        query.reply_err(error_payload(message), encoding=zenoh.Encoding.APPLICATION_JSON)

    def _start_episode(self, request: ResetRequest) -> ResetReply:
        """Validate everything first, then commit: a refused reset leaves the bridge as it was."""
        world, world_map = self.world, self.world_map
        if request.world is not None and _world_key(request.world) != self.world.name:
            world = network_world(request.world, self.config.maps)  # never any file elsewhere
            world_map = WorldMap(world, self.spec.robot.body_radius)
        assert self.sim is not None
        same_world = world is self.world
        here = self.sim.pose() if same_world else home_pose(world_map)
        episode_id = self.episode.id + 1
        task = plan_task(request, world_map, here, episode_id)
        if not same_world:
            self._install_world(world, world_map)
            assert self.sim is not None
        self.sim.reset(task.start)
        self._settle()
        limit = self.config.time_limit_s if request.time_limit_s is None else request.time_limit_s
        self.episode = _Episode(
            id=episode_id,
            state=EpisodeState.RUNNING,
            start=task.start,
            goal=task.goal,
            start_time=self.now,
            time_limit_s=limit,
        )
        self._last_command_wall = None
        self._reanchor = True
        self._goals.align(self.now)  # due now: the goal goes out before the first scan
        self._publish_goal()
        self._goals.due(self.now)
        self._pub_episode.put(self.status().to_json())
        return ResetReply(
            episode=episode_id,
            world=world.name,
            start=task.start,
            goal=task.goal,
            euclidean_m=task.euclidean_m,
            geodesic_m=task.geodesic_m,
            time_limit_s=limit,
            stamp=self.stamp(),
        )

    def _settle(self) -> None:
        """One control period at rest after placing the robot: it lands on its wheels, and the
        next stamp is certainly newer than any scan an old answer could refer to."""
        assert self.sim is not None
        self.sim.set_wheel_speeds(0.0, 0.0)
        for _ in range(self._steps_per_period):
            self.sim.step(self.sim.time_step)
            self.stats.steps += 1
        self._was_colliding = self.sim.in_collision()

    def _install_world(self, world: World, world_map: WorldMap | None = None) -> None:
        """Build the physics for ``world`` (replacing the current one) and place the robot."""
        cfg = self.config
        if world_map is None:
            world_map = WorldMap(world, self.spec.robot.body_radius)
        pose = home_pose(world_map)
        old = self.sim
        if old is not None and cfg.gui:
            old.close()  # pybullet allows one GUI per process: the old one must go first
        kind: Any = PybulletSim
        if cfg.physics == "kinematic":
            from sim_bridge.kinematic_sim import KinematicSim  # numba: only when asked for

            kind = KinematicSim
        sim = kind(world, self.spec, gui=cfg.gui, seed=cfg.seed, odom_noise=cfg.odom_noise)
        if old is not None:
            # Carry the clock over, one period on, so stamps keep increasing.
            self._clock_offset += old.time + self.spec.control.ll_period_s
            old.close()
        self.sim, self.world, self.world_map = sim, world, world_map
        sim.reset(pose)

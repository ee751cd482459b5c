"""The pybullet robot on zenoh: what a real robot publishes, plus episodes for evaluation.

Protocol: ``docs/bridge.md`` (topics, rates, the lockstep contract, the episode queryables).

Threading: one *sim thread* owns the physics, the episode and every publication. Zenoh
callbacks never touch any of it; they only drop decoded commands and raw queries into the
:class:`~sim_bridge.bridge.loops.Inbox` and wake the sim thread, so a callback never blocks
zenoh and pybullet is only ever called from one thread. Queries are therefore answered between
physics steps, at most one 1/120 s step late in real-time mode and at once while lockstep waits
for a command.

This module is the zenoh node: the session, its publishers, subscribers and queryables, the
sensor publications and diagnostics. :class:`Bridge` owns the rest of the bridge as two
collaborators, each handed what it uses: :class:`~sim_bridge.bridge.episodes.Episodes` (the
world, its physics, the clock and the episode on it) and a
:class:`~sim_bridge.bridge.loops.SimLoop` (how the sim thread advances in the configured mode).
Settings and counters are in :mod:`sim_bridge.bridge.config`, the physics interface in
:mod:`sim_bridge.bridge.sim_backend`.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
import traceback
from types import TracebackType
from typing import Any

import zenoh

from pew_runtime.wire.stamps import wire_stamp
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import Publisher, bridge_listen, open_session, zenoh_config
from pew_runtime.wire.types import (
    Clock,
    DiagnosticLevel,
    Diagnostics,
    DiagnosticStatus,
    GoalPose,
    Image,
    Odometry,
    Scan,
)
from sim_bridge.bridge.config import BridgeConfig, BridgeStats, Schedule
from sim_bridge.bridge.episodes import Episodes, plan_task
from sim_bridge.bridge.loops import Inbox, LockstepLoop, Queries, RealtimeLoop, SimLoop
from sim_bridge.bridge.protocol import (
    EpisodeState,
    EpisodeStatus,
    ProtocolError,
    ResetRequest,
    error_payload,
    parse_status_request,
    sim_keys,
)
from sim_bridge.bridge.sim_backend import SimBackend
from sim_bridge.worlds.floorplan import World


class Bridge:
    """The simulated robot. ``with Bridge(cfg) as b: b.run()`` (or ``b.start()`` for a thread).

    Entering opens the zenoh session and declares every key; leaving stops the loop, zeroes the
    wheels, sends a last odometry and diagnostics, and closes the session and the physics.
    ``episodes`` holds the world, its physics and the episode; ``stats`` the counters.
    """

    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self.spec = config.spec
        self.keys = keys(config.ns)
        self.sim_keys = sim_keys(config.ns)
        self.stats = BridgeStats()
        self._inbox = Inbox()
        self._thread: threading.Thread | None = None
        self._stack = contextlib.ExitStack()
        self._session: zenoh.Session | None = None
        self._opened = False  # every publisher declared (so the shutdown path may publish)
        self.episodes = Episodes(
            config, self.stats, started=self._episode_started, ended=self._episode_ended
        )
        self._loop = self._make_loop()
        self._scans = Schedule(1.0 / self.spec.lidar.rate_hz)
        self._images = Schedule(1.0 / self.spec.camera.rate_hz)
        self._odoms = Schedule(1.0 / config.odom_rate_hz)
        self._goals = Schedule(config.goal_repeat_s)
        self._diag_wall = time.monotonic()
        self._diag_mark = (self.now, self.stats.steps, self.stats.periods, 0)
        if config.goal is not None:
            # Validate the launch task now, so the CLI fails before opening any session.
            self._launch: ResetRequest | None = ResetRequest(start=config.start, goal=config.goal)
            episodes = self.episodes
            plan_task(self._launch, episodes.world_map, episodes.sim.pose(), episode_id=1)
        else:
            self._launch = None

    def _make_loop(self) -> SimLoop:
        cfg = self.config
        loop = LockstepLoop if cfg.lockstep else RealtimeLoop
        return loop(
            self._inbox,
            self.episodes,
            self.stats,
            publish_due=self._publish_due,
            diagnostics=self._maybe_diagnostics,
            answer=self._answer_queries,
            command_timeout_s=cfg.lockstep_timeout_s if cfg.lockstep else cfg.cmd_timeout_s,
        )

    # ------------------------------------------------------------------------------ state
    @property
    def sim(self) -> SimBackend | None:
        """The physics of the current world; None once the bridge is closed."""
        return None if self.episodes.closed else self.episodes.sim

    @property
    def world(self) -> World:
        return self.episodes.world

    def status(self) -> EpisodeStatus:
        """The episode as ``sim/status`` reports it (call from the sim thread)."""
        return self.episodes.status()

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
            listen=bridge_listen(cfg.port),
            connect=[],
            config_file=cfg.zenoh_config_file,
            credentials_file=cfg.zenoh_credentials_file,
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
            self.episodes.start(self._launch)

    def _publisher(self, key: str, **kwargs: Any) -> Publisher:
        assert self._session is not None
        return self._stack.enter_context(Publisher(self._session, key, **kwargs))

    def _declare(self, entity: Any) -> None:
        self._stack.callback(entity.undeclare)

    def _close(self) -> None:
        self.stop()
        if not self.episodes.closed:
            self.episodes.hold()
            if self._opened:
                # The last word on the wire: a stopped robot and its final counters.
                with contextlib.suppress(zenoh.ZError):
                    self._publish_odom(self.stamp())
                    self._publish_diagnostics()
        self._opened = False
        self._stack.close()
        self._session = None
        self.episodes.close()

    def start(self) -> None:
        """Run the loop in a background thread (tests, benchmarks)."""
        if self._thread is not None:
            raise RuntimeError("bridge already started")
        self._thread = threading.Thread(target=self.run, name="sim-bridge", daemon=True)
        self._thread.start()

    def request_stop(self) -> None:
        """Ask the loop to end. Only flips a flag, so it is safe in a signal handler."""
        self._loop.request_stop()

    def stop(self) -> None:
        """Stop the loop and wait for it (when it runs in a thread)."""
        self._loop.request_stop()
        self._inbox.wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)
            self._thread = None

    def run(self) -> None:
        """The sim loop, until :meth:`stop`; the wheels are zeroed on every way out."""
        if self._session is None:
            raise RuntimeError("enter the bridge (with Bridge(...) as b) before running it")
        try:
            self._loop.run()
        finally:
            if not self.episodes.closed:
                self.episodes.hold()

    # ------------------------------------------------------------------------------ clock
    @property
    def now(self) -> float:
        """Bridge sim time: monotonic over resets and world reloads."""
        return self.episodes.now

    def stamp(self) -> float:
        """``now`` as receivers will decode it (so echoed stamps compare equal)."""
        return self.episodes.stamp()

    # ------------------------------------------------------------------------------ episodes
    # Episodes calls these on the sim thread: the loop hears of the episode, then the wire does.
    def _episode_started(self) -> None:
        self._loop.episode_started()
        # Every sensor's grid starts at the episode's first instant (the goal is due now, so it
        # goes out before the first scan): which camera frame a step sees is then the same in
        # every run of an episode, however long the bridge idled before the reset.
        for schedule in (self._scans, self._images, self._odoms, self._goals):
            schedule.restart(self.now)
        self._publish_goal()
        self._goals.due(self.now)
        self._publish_episode()

    def _episode_ended(self) -> None:
        self._loop.episode_ended()
        self._publish_episode()

    def _publish_episode(self) -> None:
        self._pub_episode.put(self.episodes.status().to_json())

    # ------------------------------------------------------------------------------ publishing
    def _publish_due(self, force_scan: bool = False) -> float:
        """Publish every sensor due now, the scan last (docs/bridge.md, "Topics": order within
        one instant); the stamp."""
        now, stamp = self.now, self.stamp()
        odom_due, image_due = self._odoms.due(now), self._images.due(now)
        image_due = image_due or (force_scan and self.config.camera_every_step)
        scan_due = self._scans.due(now) or force_scan
        if odom_due or scan_due:
            self._pub_clock.put(Clock(stamp))
            self._publish_odom(stamp)
        episodes = self.episodes
        if image_due:
            self._pub_image.put(Image(stamp, episodes.sim.camera()))
            self.stats.images_sent += 1
        if episodes.episode.state is EpisodeState.RUNNING and self._goals.due(now):
            self._publish_goal()
        if scan_due:
            self._pub_scan.put(Scan.for_spec(stamp, episodes.sim.scan(), self.spec))
            self.stats.scans_sent += 1
        return stamp

    def _publish_odom(self, stamp: float) -> None:
        o = self.episodes.sim.odometry()
        self._pub_odom.put(Odometry(stamp, o.x, o.y, o.yaw, o.vx, o.vy, o.wz))
        self.stats.odoms_sent += 1

    def _publish_goal(self) -> None:
        ep = self.episodes.episode
        assert ep.goal is not None
        # The episode's start stamp every time: same stamp and position = the same goal.
        self._pub_goal.put(GoalPose(wire_stamp(ep.goal_stamp), ep.goal[0], ep.goal[1]))

    def _maybe_diagnostics(self) -> None:
        if time.monotonic() - self._diag_wall >= self.config.diagnostics_period_s:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        wall = time.monotonic()
        s, ep = self.stats, self.episodes.episode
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
            "world": self.episodes.world.name,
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

    def _answer_queries(self, queries: Queries) -> None:
        for kind, query in queries:
            self._answer(kind, query)

    def _answer(self, kind: str, query: zenoh.Query) -> None:
        payload = b"" if query.payload is None else query.payload.to_bytes()
        try:
            if kind == "reset":
                body = self.episodes.start(ResetRequest.from_json(payload)).to_json()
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

"""The pybullet robot on zenoh: what a real robot publishes, plus episodes for evaluation.

Protocol: ``docs/bridge.md`` (topics, rates, the lockstep contract, the episode queryables).

Threading: one *sim thread* owns the physics, the episode and every publication. Zenoh
callbacks never touch any of it; they only drop decoded commands and raw queries into an
:class:`_Inbox` and wake the sim thread, so a callback never blocks zenoh and pybullet is only
ever called from one thread. Queries are therefore answered between physics steps, at most one
1/120 s step late in real-time mode and at once while lockstep waits for a command.

This module is the zenoh node: the session, its publishers, subscribers and queryables, the
sensor publications and diagnostics. The rest of the bridge lives by concern, and the names
other code imports are re-exported here: :mod:`sim_bridge.bridge.config` (settings,
counters), :mod:`sim_bridge.bridge.episodes` (tasks, episodes, world loading),
:mod:`sim_bridge.bridge.loops` (the real-time and lockstep loops and the inbox) and
:mod:`sim_bridge.bridge.sim_backend` (the physics interface and its two implementations).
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
from sim_bridge.bridge.config import BridgeConfig, BridgeStats, _Schedule
from sim_bridge.bridge.episodes import _Episode, _EpisodeHost, plan_task
from sim_bridge.bridge.loops import _Inbox, _Loops
from sim_bridge.bridge.protocol import (
    EpisodeState,
    ProtocolError,
    ResetRequest,
    error_payload,
    parse_status_request,
    sim_keys,
)
from sim_bridge.bridge.sim_backend import SimBackend
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.floorplan import World


class Bridge(_EpisodeHost, _Loops):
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
        self.sim: SimBackend | None = None  # set by _install_world
        world = config.world if isinstance(config.world, World) else load_world(config.world)
        self._install_world(world)
        assert self.sim is not None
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
            self._launch: ResetRequest | None = ResetRequest(start=config.start, goal=config.goal)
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

"""The real-time runtime: sensor streams in, PEW -> HL -> LL, wheel commands out.

Threads (real time, :mod:`pew_runtime.node.loop_threads`), each on its own
:class:`~pew_runtime.node.loops.RateLoop`:

* **LL** at the spec's control rate, phase-aligned to the scan stream: newest valid scan and
  odometry -> LL observation -> LL network (or the shared ``RotationTask`` while a rotation
  subgoal runs) -> ``cmd_wheels`` stamped with the scan's stamp. It is also the watchdog for
  its inputs: with a stale or missing scan or odometry, or nothing to do, it commands zero, so a
  stop goes out within one control period of the data going stale. A scan arriving inside the
  tick's window is answered in zenoh's callback thread at once (a *claim*, see ``loops``); the
  LL thread ticks only when no scan came by deadline + slack.
* **PEW** (5 Hz): newest valid image + occupancy view of the newest valid scan -> PEW values.
* **HL** (5 Hz): when the subgoal is reached, turned, or timed out, pick the next of the 23
  subgoals from ``[beams || goal polar || PEW values]``.
* **watchdog** (LL rate): if the LL thread itself stalls, command zero.
* **diagnostics** (1 Hz): state, loop rates/jitter/overruns, inference and data-age
  percentiles, message counts (``diagnostics``).

onnxruntime releases the GIL while it runs and every session has one intra-op thread, so a
slow PEW model never delays an LL tick; the PEW and diagnostics threads also run at a higher
nice value, so on a busy CPU the scheduler lets the LL path preempt them. Locks are held for a
few assignments only, never around inference.

Lockstep simulation (``sim.enabled``): one thread runs the same ticks one scan at a time on
simulated time, in the order :mod:`pew_runtime.node.lockstep` sets. What the runtime
reports is built in :mod:`pew_runtime.node.diagnostics` from what the runtime hands it (a
locked :class:`~pew_runtime.node.diagnostics.NavigationView`); its inputs are
:mod:`pew_runtime.node.inputs`, its wheel commands go out through
:mod:`pew_runtime.node.commands`; zenoh binds both ends in :mod:`pew_runtime.node.zenoh_runtime`.

Bad input never crashes a loop: undecodable bytes and messages that fail validation are
counted per stream and reported; an invalid scan counts as no scan. Every error inside a loop
is caught and counted (:mod:`pew_runtime.node.faults`); one in the LL or HL also commands zero
and fails the goal (a PEW error only starves the HL of fresh values, which stops it deciding).
:meth:`Runtime.stop` ends with a zero command as the last message published.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from pew_runtime.contract.navigation import (
    TIME_EPS_S,
    decode_action,
    greedy_allowed,
    turn_back_setting,
)
from pew_runtime.contract.observation import (
    LLObservationBuffer,
    clean_ranges,
    hl_lidar_observation,
    hl_observation,
    occupancy_view,
    polar,
)
from pew_runtime.contract.roles import DWA_ROLES, LIDAR_ROLES, PEW_HRL_ROLES
from pew_runtime.contract.spec import Spec
from pew_runtime.node import diagnostics
from pew_runtime.node.camera import Camera
from pew_runtime.node.commands import ZERO, CommandOutput, Outputs
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.config_limits import check_limits
from pew_runtime.node.diagnostics import NavigationView
from pew_runtime.node.faults import FaultGuard
from pew_runtime.node.goals import GoalIntake
from pew_runtime.node.inputs import Inputs, Sample
from pew_runtime.node.lockstep import Lockstep
from pew_runtime.node.loop_threads import BACKGROUND_NICE, LoopThreads, lower_thread_priority
from pew_runtime.node.loops import (
    Alignment,
    MidpointPhase,
    MonotonicClock,
    RateLoop,
    RollingStats,
    TimeSource,
)
from pew_runtime.node.navigator import (
    GOAL_ACTION,
    ActiveSubgoal,
    Navigator,
    NavState,
    odom_pose,
)
from pew_runtime.node.tick_trace import CHECKED, CLAIMED, INFERRED, OBSERVED, PUBLISHED, TickTrace
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.types import Diagnostics, Odometry, PewValues, Scan, Subgoal, WheelCommand

# The model sets the runtime drives (the paper's method, the Lidar + Target ablation, DWA) are
# in pew_runtime.contract.roles.
ROLES = PEW_HRL_ROLES


class ModelLike(Protocol):
    """What the runtime needs of a model (``pew_runtime.contract.models.LoadedModel``; stubs in
    tests)."""

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]: ...


# ----------------------------------------------------------------------------------------------
# The runtime
# ----------------------------------------------------------------------------------------------


class Runtime:
    """Run the three models over ``inputs``/``outputs``; ``with Runtime(...) as rt:`` or
    ``start()``/``stop()``. Tick methods (``ll_tick``, ``pew_tick``, ``hl_tick``,
    ``ll_iteration``, ``sim_step``) are public so tests drive them under a fake clock."""

    def __init__(
        self,
        models: Mapping[str, ModelLike],
        inputs: Inputs,
        outputs: Outputs,
        spec: Spec,
        config: RuntimeConfig,
        *,
        clock: TimeSource | None = None,
    ) -> None:
        # The HL role decides the set: "hl" needs a PEW model (and a camera), "hl-lidar" none.
        lidar_only = not config.sensors.camera or "hl" not in models
        roles = LIDAR_ROLES if "hl-lidar" in models and lidar_only else ROLES
        if config.navigation.controller == "dwa":
            roles = DWA_ROLES
        elif not config.sensors.camera and "hl-lidar" not in models:
            raise ValueError(
                "sensors.camera = false needs the lidar-only HL (role hl-lidar), and the "
                f"models given are {sorted(models)}"
            )
        missing = [r for r in roles if r not in models]
        if missing:
            raise ValueError(
                f"runtime needs models for roles {list(ROLES)} or {list(LIDAR_ROLES)} "
                f"(or {list(DWA_ROLES)} with navigation.controller = 'dwa'); missing {missing}"
            )
        check_limits(config, spec)  # the ranges pew-nav run refuses at start (ConfigError)
        self.hl_role = roles[-2] if len(roles) > 1 else None
        self.uses_pew = "pew" in roles
        self.models, self.inputs, self.outputs = models, inputs, outputs
        self.spec, self.config, self.lidar = spec, config, spec.lidar
        # The turn-back rule follows the HL model's training unless the config says otherwise.
        hl_info = getattr(models.get(self.hl_role), "info", None) if self.hl_role else None
        trained = bool(hl_info and hl_info.training_config.get("no_turn_back", False))
        self.no_turn_back, self.turn_back_reason = turn_back_setting(
            config.navigation.no_turn_back, trained
        )
        # The LL observation, built in place; the pre-warm (which can overlap a claimed tick)
        # has its own. Ticks never overlap each other (loops: one claim at a time).
        self._ll_obs_buf = LLObservationBuffer(spec)
        self._prewarm_obs_buf = LLObservationBuffer(spec)
        # Stage timestamps of claimed LL ticks (loops.ll_trace_file; pew-nav bench --trace).
        self._tick_trace = TickTrace() if config.loops.ll_trace_file else None
        self._traced: TickTrace | None = None  # set while a claimed tick runs
        self.clock: TimeSource = clock or MonotonicClock()
        self.sim = config.sim.enabled
        self.decide_at_subgoal_end = config.navigation.decisions == "subgoal-end"
        loops, window = config.loops, config.loops.stats_window
        contact = config.navigation.contact_distance_m
        self.nav = Navigator(spec, spec.robot.body_radius if contact is None else contact)

        ll_period = spec.control.ll_period_s
        pew_period = 1.0 / (loops.pew_rate_hz or spec.control.pew_rate_hz)
        hl_period = 1.0 / (loops.hl_rate_hz or spec.control.hl_rate_hz)
        align = Alignment(inputs.scan.valid_trigger, loops.align_early_s, loops.align_slack_s)
        self.ll_loop = RateLoop("ll", ll_period, self.clock, alignment=align, window=window)
        # The other loops tick midway between scans, never on top of the scan's callback.
        scans = inputs.scan.valid_trigger
        between = MidpointPhase(scans, 1.0 / spec.lidar.rate_hz) if loops.between_scans else None
        kw = {"between": between, "window": window}
        self.pew_loop = RateLoop("pew", pew_period, self.clock, **kw)
        self.hl_loop = RateLoop("hl", hl_period, self.clock, **kw)
        self.watchdog_loop = RateLoop("watchdog", ll_period, self.clock, **kw)
        self.diagnostics_loop = RateLoop(
            "diagnostics", 1.0 / loops.diagnostics_rate_hz, self.clock, **kw
        )

        self.inference = {role: RollingStats(window) for role in ROLES}
        self.data_age = RollingStats(window)
        self.counts = dict.fromkeys(diagnostics.RUNTIME_COUNTS, 0)
        self.stale_reason = "no valid scan yet"
        self._lock = threading.Lock()  # navigation state and PEW values
        self._pew: tuple[np.ndarray, float] | None = None  # values (9, 5) and when computed
        # (goal version, action) of the HL's last decision: the turn-back rule's "previous".
        self._hl_last: tuple[int, int] = (-1, -1)
        self.goals = GoalIntake(
            inputs.goal,
            inputs.tf,
            config.navigation.odom_frame,
            self.nav,
            self.counts,
            self.sim,
            odom=inputs.odom,
        )
        self._ll_scan_seq = 0
        self._pew_image_seq = 0
        # Images converted for the PEW model off the ticks (a thread of their own once started).
        self.camera = Camera(
            inputs.image,
            spec.camera,
            inputs.image_adapter,
            config.sensors.image_max_pixels,
            self.clock,
            self.counts,
        )
        self.commands = CommandOutput(
            outputs, spec, config.navigation, self.counts, self.clock, self.sim
        )
        self.faults = FaultGuard(self.counts, self._fail_goal, self.commands)
        self._threads = LoopThreads(self.faults)
        self._stop = threading.Event()
        self._started = False
        self.lockstep = Lockstep(  # drives the ticks in sim_step
            self,
            inputs=inputs,
            commands=self.commands,
            faults=self.faults,
            counts=self.counts,
            clock=self.clock,
            spec=spec,
            config=config,
            pew_period_s=pew_period,
            hl_period_s=hl_period,
        )

    # ------------------------------------------------------------------------ time and data
    def _age(self, sample: Sample[Any], now: float) -> float:
        # Lockstep: message stamps are the sim time line; real time: arrival on our clock
        # (a robot's clock may be offset from ours, so its stamps are not ages).
        return now - (sample.value.stamp if self.sim else sample.received)

    def _stale(self, what: str, sample: Sample[Any], now: float, timeout: float) -> str:
        """Why ``sample`` is not fresh at ``now`` ('' if it is). A sample stamped after the sim
        clock belongs to a time line the clock has left (it went back): never fresh."""
        age = self._age(sample, now)
        if age < -TIME_EPS_S:
            return f"{what} stamped {-age:.2f} s after the clock (another time line)"
        return f"{what} {age:.2f} s old" if age > timeout else ""

    def inputs_now(self, now: float) -> tuple[Sample[Scan] | None, Sample[Odometry] | None, str]:
        """Newest valid scan and odometry, and why they cannot be used ('' if they can)."""
        wd = self.config.watchdog
        scan, odom = self.inputs.scan.latest(), self.inputs.odom.latest()
        problem = ""
        if scan is None:
            problem = "no valid scan yet"
        else:
            problem = self._stale("scan", scan, now, wd.scan_timeout_s)
        if odom is None:
            problem = problem or "no valid odometry yet"
        else:
            problem = problem or self._stale("odometry", odom, now, wd.odom_timeout_s)
        return scan, odom, problem

    def new_time_line(self, reason: str, now: float) -> None:
        """The sim clock went back (lockstep): nothing from the old time line is fresh, the
        goal is dropped (a goal stamped after ``now`` was the old line's), PEW values too."""
        self.counts["time_line_resets"] += 1
        with self._lock:
            self.goals.clear(reason, keep=lambda g: g.value.stamp <= now + TIME_EPS_S)
            self._pew = None
            self._hl_last = (-1, -1)

    def _infer(self, role: str, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        out = self.models[self.hl_role if role == "hl" else role].run(**inputs)
        self.inference[role].add(time.perf_counter() - t0)
        return out

    def _fail_goal(self, reason: str) -> None:
        """The fault guard's stop: the goal fails (its zero command follows)."""
        with self._lock:
            self.nav.fail(reason)

    @property
    def last_error(self) -> str:
        """The newest error a loop caught (``faults``), or the trace's; never the pre-warm's
        (``faults.last_prewarm_error``)."""
        return self.faults.last_error

    @property
    def stopping(self) -> bool:
        """:meth:`stop` has begun."""
        return self._stop.is_set()

    def poll_goal(self, now: float, scan_order: int | None = None) -> bool:
        """Take a new goal (``GoalIntake.poll``, under the lock); in lockstep only one that
        arrived before the scan numbered ``scan_order``. True if one was taken."""
        with self._lock:
            if scan_order is not None:
                self.goals.scan_order = scan_order
            return self.goals.poll(now)

    # ------------------------------------------------------------------------------ LL tick
    def ll_tick(self, now: float, stamp: float | None = None) -> None:
        """One control period: a wheel command from the newest valid scan and odometry.

        ``stamp`` is the scan stamp to answer (lockstep); by default the newest valid scan's.
        """
        scan, odom, problem = self.inputs_now(now)
        new_scan = scan is not None and scan.seq != self._ll_scan_seq
        if new_scan and scan is not None:
            self.counts["scans_skipped"] += max(0, scan.seq - self._ll_scan_seq - 1)
        else:
            self.counts["ll_ticks_without_new_scan"] += 1
        if stamp is None:
            stamp = scan.value.stamp if scan is not None else self.commands.answer_stamp
        self.commands.answer_stamp = stamp
        subgoal = None
        # The observation's beams and the nearest range for the contact check, in one pass
        # outside the lock.
        buf = self._ll_obs_buf
        nearest = None if problem or scan is None else buf.set_scan(scan.value.ranges)
        with self._lock:
            self.goals.poll(now)
            if problem and not self.stale_reason:
                self.counts["stale_stops"] += self.nav.state == NavState.NAVIGATING
            self.stale_reason = problem
            if nearest is not None and self.nav.state == NavState.NAVIGATING:
                assert odom is not None
                o = odom.value
                if not self.nav.check_terminal((o.x, o.y, o.yaw), nearest):
                    subgoal = self.nav.subgoal
        wheels = ZERO
        if trace := self._traced:
            trace.mark(CHECKED)
        if subgoal is not None:
            assert odom is not None
            wheels = self._ll_command(subgoal, buf, odom.value)
        self.commands.publish(stamp, wheels)
        if trace:
            trace.mark(PUBLISHED)
        if new_scan and scan is not None:
            self._ll_scan_seq = scan.seq
            self.data_age.add(self.clock.now() - scan.received)

    def _ll_command(
        self, sg: ActiveSubgoal, buf: LLObservationBuffer, odom: Odometry
    ) -> tuple[float, float]:
        """Wheel speeds for the subgoal; ``buf`` holds this tick's scan already."""
        if sg.rotation is not None:
            if sg.rotated:
                return ZERO  # turned; the HL picks the next subgoal at its next tick
            wheels, done = sg.rotation.command(float(odom.yaw))
            if done:
                with self._lock:
                    sg.rotated = True
            return float(wheels[0]), float(wheels[1])
        obs = buf.set_state((odom.x, odom.y, odom.yaw), sg.xy, odom.vx, odom.wz)
        if trace := self._traced:
            trace.mark(OBSERVED)
        out = self._infer("ll", obs=obs)["wheel_speeds"]
        if trace:
            trace.mark(INFERRED)
        if out.size != 2:
            raise ValueError(f"LL model gave wheel speeds {out!r}")
        left, right = float(out.flat[0]), float(out.flat[1])
        if not (math.isfinite(left) and math.isfinite(right)):
            raise ValueError(f"LL model gave wheel speeds {out!r}")
        limit = self.spec.robot.max_wheel_speed
        return min(max(left, -limit), limit), min(max(right, -limit), limit)

    def ll_prewarm(self) -> bool:
        """A dry LL tick on the newest inputs, a moment before the next scan is due: the same
        decode (of the newest valid scan's payload), contact check, observation, network and
        encode as the tick, nothing published or changed. On a shared or power-saving CPU the
        caches go cold within milliseconds of idling, and a cold tick costs several times a warm
        one (docs/results.md, "The cold LL tick"). Returns whether the next tick will run the LL
        network (False: nothing worth keeping warm). Never raises."""
        try:
            payload = self.inputs.scan.last_payload
            if payload is not None:
                decode(Scan, payload)
            scan, odom = self.inputs.scan.latest(), self.inputs.odom.latest()
            sg = self.nav.subgoal  # one reference read; the subgoal object is never mutated here
            if scan is None or odom is None or sg is None or sg.rotation is not None:
                return False
            buf = self._prewarm_obs_buf
            buf.set_scan(scan.value.ranges)
            o = odom.value
            obs = buf.set_state((o.x, o.y, o.yaw), sg.xy, o.vx, o.wz)
            out = self.models["ll"].run(obs=obs)["wheel_speeds"]
            encode(WheelCommand(stamp=scan.value.stamp, left=float(out.flat[0]), right=0.0))
            return True
        except Exception as exc:  # a warm-up must never cost a tick; count it and carry on
            # Kept apart from last_error: the tick itself reports what really goes wrong.
            self.counts["prewarm_errors"] += 1
            self.faults.last_prewarm_error = f"ll prewarm: {type(exc).__name__}: {exc}"
            return False

    def _on_scan_arrival(self, arrival: float) -> None:
        """A scan arrived (zenoh's callback thread): run the LL tick here, now, if its window
        is open (see loops: claims). Saves the hand-over to the LL thread, otherwise a large
        part of the runtime's share of scan -> command and of its jitter (docs/results.md,
        "Ticking in the scan's callback thread"). Never raises: this runs inside zenoh's
        callback."""
        try:
            tick = self.ll_loop.claim(arrival)
        except Exception as exc:
            self.faults.fault("ll claim", exc, stop_robot=True)
            return
        if tick is None:
            return
        trace = self._tick_trace
        if trace is not None:
            trace.mark(CLAIMED)
            self._traced = trace
        try:
            self.faults.run("ll", self.control_tick, self.clock.now(), True)
        finally:
            self._traced = None
            self.ll_loop.finish(tick)
        if trace is not None:
            trace.commit(self.commands.answer_stamp)

    def ll_iteration(self) -> bool:
        """Wait for the next LL tick and run it; False once stopped."""
        tick = self.ll_loop.wait()
        if tick is None:
            return False
        try:
            self.faults.run("ll", self.control_tick, self.clock.now(), True)
        finally:
            self.ll_loop.finish(tick)
        return True

    def control_tick(self, now: float) -> None:
        """A real-time LL period: with ``navigation.decisions = "subgoal-end"`` first the
        decision the ending subgoal calls for (PEW, then HL), then the LL on the new subgoal,
        so the command of the tick a subgoal ends already steers to the next, as in training."""
        if self.decide_at_subgoal_end:
            self.poll_goal(now)  # a goal that came since the last tick is decided on now
            if self.decision_due(now):
                self.decide(now)
        self.ll_tick(now)

    # ------------------------------------------------------------------------------ decisions
    def decision_due(self, now: float) -> bool:
        """Navigating with no subgoal, or the current one has just ended. A turn ends at the
        tick whose yaw is within tolerance (the env checks it before moving);
        ``RotationTask.command`` changes nothing when called again at the same yaw, so the LL's
        own call in this tick agrees with this one."""
        _, odom, problem = self.inputs_now(now)
        with self._lock:
            nav = self.nav
            if problem or nav.state != NavState.NAVIGATING or nav.goal is None:
                return False
            sg = nav.subgoal
            if sg is None:
                return True
            assert odom is not None
            pose = odom_pose(odom.value)
            if sg.rotation is not None and not sg.rotated:
                _, sg.rotated = sg.rotation.command(float(pose[2]))
            return nav.subgoal_outcome(pose, now) is not None

    def decide(self, now: float) -> None:
        """PEW on the newest image and scan, then the HL: one decision, now. A failing PEW
        leaves the HL waiting for values (the robot stops, as with stale inputs); a failing HL
        fails the goal."""
        if self.uses_pew:
            self.faults.run("pew", self.pew_tick, now, False)
        self.faults.run("hl", self.hl_tick, now, True)

    # ----------------------------------------------------------------------------- PEW tick
    def pew_tick(self, now: float) -> None:
        if not self.uses_pew:
            return  # an hl-lidar set: nothing to perceive
        # Converted on the camera's thread already (this tick only takes the array), or here
        # where no such thread runs (lockstep, ticks driven by hand).
        image, scan = self.camera.frame(), self.inputs.scan.latest()
        wd = self.config.watchdog
        if image is None or self._stale("image", image, now, wd.image_timeout_s):
            self.counts["pew_skipped"] += 1
            return
        if scan is None or self._stale("scan", scan, now, wd.scan_timeout_s):
            self.counts["pew_skipped"] += 1
            return
        if self._pew_image_seq:
            self.counts["images_skipped"] += max(0, image.seq - self._pew_image_seq - 1)
        self._pew_image_seq = image.seq
        occupancy = occupancy_view(scan.value.ranges, self.spec.lidar, self.spec.occupancy)
        rgb = image.value.data[None]
        values = np.asarray(self._infer("pew", rgb=rgb, occupancy=occupancy[None])["pew"][0])
        if values.shape != (self.spec.subgoals.n_grid, 5) or not np.all(np.isfinite(values)):
            raise ValueError(f"PEW model gave values of shape {values.shape} (or not finite)")
        values = values.astype(np.float32)
        with self._lock:
            self._pew = (values, now)
        self.outputs.put("pew_values", PewValues(values=values))

    # ------------------------------------------------------------------------------ HL tick
    def hl_tick(self, now: float) -> None:
        """Pick the next subgoal when there is a goal and the current one is over."""
        scan, odom, problem = self.inputs_now(now)
        with self._lock:
            self.goals.poll(now)
            if problem or self.nav.state != NavState.NAVIGATING or self.nav.goal is None:
                return
            assert scan is not None and odom is not None
            pose = odom_pose(odom.value)
            if self.nav.check_terminal(
                pose, float(clean_ranges(scan.value.ranges, self.lidar).min())
            ):
                return
            self.nav.end_subgoal(pose, now)
            if self.nav.subgoal is not None:
                return
            pew_age = math.inf if self._pew is None else now - self._pew[1]
            stale = not -TIME_EPS_S <= pew_age <= self.config.navigation.pew_max_age_s
            if self.uses_pew and stale:
                self.counts["hl_waiting_for_pew"] += 1
                return
            pew = self._pew[0] if self.uses_pew and self._pew is not None else None
            goal, version = self.nav.goal.copy(), self.nav.goal_version
            if self.hl_role is None:  # DWA: the goal is the one subgoal
                self.nav.start_subgoal(ActiveSubgoal(GOAL_ACTION, goal, now))
        if self.hl_role is None:
            frame = odom.value.frame_id or self.config.navigation.odom_frame
            self.outputs.put(
                "subgoal",
                Subgoal(stamp=odom.value.stamp, x=float(goal[0]), y=float(goal[1]), frame_id=frame),
            )
            return
        goal_polar = polar(pose, goal)
        if pew is None:
            obs = hl_lidar_observation(scan.value.ranges, goal_polar, self.spec)[None]
        else:
            obs = hl_observation(scan.value.ranges, goal_polar, pew, self.spec)[None]
        out = self._infer("hl", obs=obs)
        if self.no_turn_back:
            last_version, last_action = self._hl_last
            previous = last_action if last_version == version else -1
            action = int(greedy_allowed(out["q_values"], np.array([previous]), self.spec)[0])
        else:
            action = int(np.asarray(out["action"]).reshape(-1)[0])
        self._hl_last = (version, action)
        try:
            target = decode_action(action, pose, self.spec)
        except ValueError as exc:
            raise ValueError(f"HL model: {exc}") from None
        subgoal = ActiveSubgoal(action, target.xy, now, rotation=target.rotation)
        with self._lock:
            if self.nav.state != NavState.NAVIGATING or self.nav.goal_version != version:
                return  # a new goal (or a stop) came in while the HL ran
            self.nav.start_subgoal(subgoal)
        frame = odom.value.frame_id or self.config.navigation.odom_frame
        x, y = float(subgoal.xy[0]), float(subgoal.xy[1])
        self.outputs.put("subgoal", Subgoal(stamp=odom.value.stamp, x=x, y=y, frame_id=frame))

    # ------------------------------------------------------------------------ watchdog tick
    def watchdog_tick(self, now: float) -> None:
        """The LL thread itself stuck (inference hang, GIL hog): stop the wheels anyway."""
        if now - self.commands.last_time > self.config.watchdog.stall_timeout_s:
            self.counts["stalls"] += 1
            self.commands.publish_zero()

    def stop_stale(self, problem: str) -> None:
        """Stale inputs found outside a tick (lockstep's sim-time watchdog): report ``problem``
        as the LL tick would, and command zero."""
        with self._lock:
            self.stale_reason = problem
        self.commands.publish_zero()

    # ----------------------------------------------------------------------------- lockstep
    def sim_step(self, wait_s: float = 0.1) -> bool:
        """Handle the next scan in lockstep (or, with none within ``wait_s``, the sim-time
        watchdog). Returns False once stopped."""
        return self.lockstep.step(wait_s)

    # ------------------------------------------------------------------------- diagnostics
    def state(self) -> NavState:
        """idle, navigating, arrived, failed, or stopped-stale (navigating, inputs stale)."""
        with self._lock:
            return self._state_locked()

    def navigation_view(self) -> NavigationView:
        """The navigation state diagnostics report, copied under the lock."""
        with self._lock:
            nav = self.nav
            sg = nav.subgoal or nav.last_subgoal
            return NavigationView(
                state=self._state_locked(),
                reason=nav.reason
                or (self.stale_reason if nav.goal is not None else "")
                or self.goals.problem,
                counts=dict(nav.counts),
                goal=None if nav.goal is None else tuple(float(v) for v in nav.goal),
                subgoal_action=None if sg is None else sg.action,
                subgoal_kind=None if sg is None else sg.kind,
                subgoal_active=nav.subgoal is not None,
                subgoal_rotation_rad=(
                    None if sg is None or sg.rotation is None else sg.rotation.relative
                ),
                pew_age_s=math.nan if self._pew is None else self.now() - self._pew[1],
                goal_frame=self.goals.frame,
                goal_problem=self.goals.problem,
            )

    def snapshot(self) -> dict[str, Any]:
        """Everything diagnostics report, as numbers (seconds, counts)."""
        return diagnostics.snapshot(self)

    def _state_locked(self) -> NavState:
        state = self.nav.state
        return NavState.STALE if state == NavState.NAVIGATING and self.stale_reason else state

    def now(self) -> float:
        """The runtime's time: its clock, or in lockstep sim time (the clock topic, else the
        stamp of the scan being answered)."""
        if not self.sim:
            return self.clock.now()
        clock = self.inputs.clock.latest()
        return clock.value.stamp if clock is not None else self.commands.answer_stamp

    def diagnostics_message(self) -> Diagnostics:
        return diagnostics.diagnostics_message(self)

    def diagnostics_tick(self, _: float) -> None:
        self.outputs.put("diagnostics", self.diagnostics_message())

    # --------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        if self._started:
            raise RuntimeError("runtime already started")
        self._started = True
        self.commands.last_time = self.clock.now()
        threads = self._threads
        if self.sim:
            threads.spawn("sim", self._run_sim)
        else:

            def ll_body() -> None:
                while self.ll_iteration():
                    pass

            self.ll_loop.enable_claims()
            if self.config.loops.ll_prewarm_s > 0:
                loops = self.config.loops
                self.ll_loop.enable_prewarm(
                    self.ll_prewarm, loops.ll_prewarm_s, loops.ll_spin_s, loops.ll_rewarm_s
                )
            self.inputs.scan.on_arrival = self._on_scan_arrival
            self.inputs.scan.trace = self._tick_trace
            threads.spawn("ll", ll_body)
            if self.uses_pew:

                def camera_body() -> None:
                    lower_thread_priority(BACKGROUND_NICE)  # the LL path preempts it
                    self.camera.run(self._stop)

                self.camera.threaded = True  # from now on no tick converts an image
                threads.spawn("camera", camera_body)
            if not self.decide_at_subgoal_end:  # else PEW and HL run inside control_tick
                pew_cpus = self.config.loops.pew_cpus
                threads.run_loop(
                    self.pew_loop, self.pew_tick, False, nice=BACKGROUND_NICE, cpus=pew_cpus
                )
                threads.run_loop(self.hl_loop, self.hl_tick, True)
            threads.run_loop(self.watchdog_loop, self.watchdog_tick, False)
        threads.run_loop(self.diagnostics_loop, self.diagnostics_tick, False, nice=BACKGROUND_NICE)

    def _run_sim(self) -> None:
        while self.sim_step():
            pass

    def stop(self, join_timeout_s: float = 2.0) -> None:
        """Stop every loop, then send the final zero command (the last message published)."""
        if self.commands.closed:
            return
        self._stop.set()
        self.inputs.scan.on_arrival = None
        for loop in (self.ll_loop, self.pew_loop, self.hl_loop, self.watchdog_loop):
            loop.stop()
        self.diagnostics_loop.stop()
        self._threads.join(join_timeout_s)
        self.inputs.close()
        if self._tick_trace is not None:
            try:
                self._tick_trace.save(self.config.loops.ll_trace_file)
            except OSError as exc:  # the trace is a measurement aid; the stop must go on
                self.faults.last_error = f"ll trace: {exc}"
        try:
            self.commands.publish_zero()
        finally:
            self.commands.close()
            self.outputs.close()

    @property
    def stopped(self) -> bool:
        return self.commands.closed

    @property
    def alive(self) -> bool:
        """False if a loop thread died (it should not: loops catch everything)."""
        return self._threads.alive

    def __enter__(self) -> Runtime:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

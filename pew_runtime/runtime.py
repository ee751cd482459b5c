"""The onboard runtime: sensor streams in, PEW -> HL -> LL, wheel commands out.

Threads (real time), each on its own :class:`~pew_runtime.loops.RateLoop`:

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
  percentiles, message counts.

onnxruntime releases the GIL while it runs and every session has one intra-op thread, so a
slow PEW model never delays an LL tick; the PEW and diagnostics threads also run at a higher
nice value, so on a busy CPU the scheduler lets the LL path preempt them. Locks are held for a
few assignments only, never around inference.

Lockstep simulation (``sim.enabled``): one thread handles one scan at a time, in a fixed order
(PEW if due, HL if due, then LL) on simulated time, so the same message sequence gives the
same commands. Each scan is answered by exactly one ``cmd_wheels`` carrying its stamp. With
``sim.decisions = "subgoal-end"`` PEW and HL run in the step a subgoal ends instead of on their
schedule, as the training env decides (``pew-nav eval --through-runtime``).

Bad input never crashes a loop: undecodable bytes and messages that fail validation are
counted per stream and reported; an invalid scan counts as no scan. Every error inside a loop
is caught and counted; one in the LL or HL also commands zero and fails the goal (a PEW error
only starves the HL of fresh values, which stops it deciding). :meth:`Runtime.stop` ends with a
zero command as the last message published.
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import zenoh

from pew_runtime.config import RuntimeConfig
from pew_runtime.config_limits import check_limits
from pew_runtime.controllers import RotationTask, wheels_to_body
from pew_runtime.loops import (
    Alignment,
    Between,
    Clock,
    MonotonicClock,
    RateLoop,
    RollingStats,
    SimSchedule,
)
from pew_runtime.messages import (
    TOPICS,
    DecodeError,
    DiagnosticLevel,
    Diagnostics,
    DiagnosticStatus,
    EncodeError,
    GoalPose,
    Image,
    Keys,
    Message,
    Odometry,
    PewValues,
    Scan,
    Subgoal,
    TFMessage,
    Twist,
    TwistStamped,
    WheelCommand,
    decode,
    encode,
    validate_goal,
    validate_image,
    validate_odometry,
    validate_scan,
    validate_stamp,
)
from pew_runtime.messages import Clock as ClockMsg
from pew_runtime.observation import (
    LLObservationBuffer,
    clean_ranges,
    grid_subgoals,
    hl_lidar_observation,
    hl_observation,
    occupancy_view,
    polar,
    rotation_angles,
    to_world_frame,
)
from pew_runtime.rmw_zenoh import Graph, rmw_keys
from pew_runtime.rmw_zenoh import Node as RmwNode
from pew_runtime.roles import DWA_ROLES, LIDAR_ROLES, PEW_HRL_ROLES
from pew_runtime.sensor_adapt import AdaptError, ImageAdapter, Mount, ScanAdapter
from pew_runtime.spec import Spec
from pew_runtime.tf_buffer import TfBuffer
from pew_runtime.tick_trace import (
    CHECKED,
    CLAIMED,
    DECODED,
    INFERRED,
    OBSERVED,
    PUBLISHED,
    STORED,
    TickTrace,
)
from pew_runtime.transport import Publisher

M = TypeVar("M")
# The model sets the runtime drives (the paper's method, the Lidar + Target ablation, DWA) are
# in pew_runtime.roles.
ROLES = PEW_HRL_ROLES
GOAL_ACTION = -1  # the ActiveSubgoal action of "the goal itself" (DWA)
# Sim-time comparisons of stamps: sums of 0.1 s steps snapped to nanoseconds carry float fuzz.
_SIM_EPS_S = 1e-6
BACKGROUND_NICE = 10  # PEW and diagnostics threads: below the LL path (see _lower_thread_priority)
DIAGNOSTIC_PREFIX = "pew_runtime: "
RATE_WARN_FRACTION = 0.05  # a loop's 5 s rate this far from its target: diagnostics warn


class ModelLike(Protocol):
    """What the runtime needs of a model (``pew_runtime.models.LoadedModel``; stubs in tests)."""

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]: ...


# ----------------------------------------------------------------------------------------------
# Inputs: latest valid sample per topic, with counts of what was refused
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sample(Generic[M]):
    value: M
    received: float  # runtime clock seconds when it arrived
    seq: int  # 1 for the first valid sample, +1 for each after
    order: int = 0  # arrival index across all streams of one Inputs (Stream.arrival_order)


def _no_order(_: Any) -> int:
    return 0


class Stream(Generic[M]):
    """Keep the newest valid sample of one topic; count undecodable and invalid ones.

    Decoding and validation run in zenoh's callback (tens of microseconds) so every bad
    message is counted when it arrives, and a bad one never replaces the last good one. Only
    valid samples pace a loop aligned to this stream (:attr:`valid_trigger`, ``on_arrival``):
    bad ones, at any rate, neither start nor re-phase an LL tick (issue 12: junk at 40-100 Hz
    next to the scans drove the LL to 13 Hz). Lockstep still answers every arrival
    (``arrivals``, ``wait_arrival``, ``last_decoded``).

    With ``reorder_window_s`` a stamped sample no newer than the newest valid one (delivered
    out of order, or a duplicate) is refused and counted as invalid (and in ``out_of_order``):
    acting on it would act on old data as if it were fresh, since ages are arrival times. Once
    the newest valid sample is older than the window, an older stamp starts a new time line
    instead (a restarted sim bridge stamps from 0 again; a robot's clock stepped back), so a
    stream never stays refused for longer than the window.
    """

    def __init__(
        self,
        name: str,
        kind: type[M],
        clock: Clock,
        validate: Callable[[M], list[str]] | None = None,
        reorder_window_s: float | None = None,
        adapt: Callable[[M], M] | None = None,
    ) -> None:
        self.name, self.kind, self._clock, self._validate = name, kind, clock, validate
        # Brings another sensor layout to the spec's before validation (sensor_adapt); raises
        # AdaptError when it cannot, which makes the message invalid with that reason.
        self._adapt = adapt
        self._reorder_window_s = reorder_window_s
        self.out_of_order = 0
        self._cond = threading.Condition(threading.Lock())
        self._latest: Sample[M] | None = None
        self._last_decoded: M | None = None
        self._last_arrival = math.nan
        self._arrivals = 0
        self.valid = 0
        self.decode_errors = 0
        self.invalid = 0
        self.last_problem = ""
        # Called with the arrival time after every valid arrival, in the thread that
        # delivered it (outside the lock); the runtime runs claimed LL ticks from it.
        self.on_arrival: Callable[[float], None] | None = None
        self.last_payload: bytes | bytearray | memoryview | None = None  # for a dry decode
        self.trace: TickTrace | None = None  # stage timestamps (loops.ll_trace_file)
        # Shared by the streams of one Inputs (``Inputs.arrival``): every arrival, good or
        # bad, takes the next number, so lockstep can order a goal against the scan of a step
        # (Runtime.sim_step), and a recorder given the payload at that moment holds the inputs
        # in exactly that order (pew-nav run --record; replays reproduce it).
        self.arrival_order: Callable[[Any], int] = _no_order
        self.last_order = 0

    # Called from zenoh's threads (or a test) ---------------------------------------------
    def offer_bytes(self, payload: bytes | bytearray | memoryview) -> None:
        trace = self.trace
        if trace is not None:
            trace.begin()
        now = self._clock.now()
        self.last_payload = payload
        try:
            value = decode(self.kind, payload)
        except DecodeError as exc:
            self._store(None, now, [f"undecodable: {exc}"], payload)
            return
        if trace is not None:
            trace.mark(DECODED)
        self._offer(value, now, payload)

    def offer(self, value: M) -> None:
        """An already decoded message (in-process feeds, tests)."""
        self._offer(value, self._clock.now())

    def _offer(self, value: M, now: float, payload: Any = None) -> None:
        if self._adapt is not None:
            try:
                value = self._adapt(value)
            except AdaptError as exc:
                self._store(value, now, [f"cannot adapt: {exc}"], payload)
                return
        try:
            # Every input's stamp may be echoed (cmd_wheels answers the scan's, a subgoal the
            # odometry's): one no Time can carry is refused here, before anything uses it.
            problems = validate_stamp(getattr(value, "stamp", 0.0))
            problems += self._validate(value) if self._validate else []
        except Exception as exc:  # a validator tripping on odd content is still bad input
            problems = [f"validation failed: {exc}"]
        self._store(value, now, problems, payload)

    def _store(self, value: M | None, now: float, problems: list[str], payload: Any = None) -> None:
        with self._cond:
            self._arrivals += 1
            self._last_arrival = now
            self.last_order = arrival = self.arrival_order(payload)
            if value is None:
                self.decode_errors += 1
                self.last_problem = problems[0]
            else:
                self._last_decoded = value
                if not problems and (order := self._order_problem(value, now)):
                    problems = [order]
                    self.out_of_order += 1
                if problems:
                    self.invalid += 1
                    self.last_problem = "; ".join(problems)
                else:
                    self.valid += 1
                    self._latest = Sample(value, now, self.valid, arrival)
            self._cond.notify_all()
        if self.trace is not None:
            self.trace.mark(STORED)
        hook = self.on_arrival
        # Only a valid sample may start (claim) a tick: junk at any rate must not pace the LL.
        if hook is not None and not problems and value is not None:
            hook(now)

    def _order_problem(self, value: M, now: float) -> str:
        """Why ``value`` is out of order ('' if it is not); the caller holds the lock."""
        latest = self._latest
        if self._reorder_window_s is None or latest is None:
            return ""
        stamp, newest = getattr(value, "stamp", None), getattr(latest.value, "stamp", None)
        if stamp is None or newest is None or stamp > newest:
            return ""
        if now - latest.received > self._reorder_window_s:
            return ""  # the newest is stale: a new time line (source restarted), not a reorder
        what = "duplicate" if stamp == newest else "out of order"
        return f"{what}: stamp {stamp:.9g} s, newest valid {newest:.9g} s"

    # Read by the loops ----------------------------------------------------------------------
    def latest(self) -> Sample[M] | None:
        with self._cond:
            return self._latest

    @property
    def last_decoded(self) -> M | None:
        """The newest decodable message, valid or not (its stamp answers a lockstep step)."""
        with self._cond:
            return self._last_decoded

    @property
    def arrivals(self) -> int:
        return self._arrivals

    @property
    def last_arrival(self) -> float:
        return self._last_arrival

    def wait_arrival(self, after: int, until: float) -> float | None:
        if self._clock.wait_for(self._cond, lambda: self._arrivals > after, until):
            return self._last_arrival
        return None

    @property
    def valid_trigger(self) -> ValidArrivals:
        """This stream's valid samples as a loop trigger (alignment, ``Between``): bad ones,
        however many, neither start nor re-phase a tick."""
        return ValidArrivals(self)

    def wait_valid(self, predicate: Callable[[Sample[M]], bool], until: float) -> bool:
        """Wait until the newest valid sample satisfies ``predicate`` (or ``until``)."""

        def ok() -> bool:
            return self._latest is not None and predicate(self._latest)

        return self._clock.wait_for(self._cond, ok, until)

    def counts(self) -> dict[str, int]:
        return {
            "received": self._arrivals,
            "valid": self.valid,
            "undecodable": self.decode_errors,
            "invalid": self.invalid,
            "out_of_order": self.out_of_order,  # included in invalid
        }


class ValidArrivals:
    """A :class:`~pew_runtime.loops.Trigger` over a stream's valid samples only."""

    def __init__(self, stream: Stream[Any]) -> None:
        self._stream = stream

    @property
    def arrivals(self) -> int:
        return self._stream.valid

    @property
    def last_arrival(self) -> float:
        latest = self._stream.latest()
        return math.nan if latest is None else latest.received

    def wait_arrival(self, after: int, until: float) -> float | None:
        s = self._stream
        if s._clock.wait_for(s._cond, lambda: s.valid > after, until):
            return self.last_arrival
        return None


def _goal_validator(odom_frame: str, any_frame: bool) -> Callable[[GoalPose], list[str]]:
    """``any_frame`` (TF on): a goal in another frame is taken once TF links it to the odometry
    frame (``Runtime._poll_goal``); without TF it is refused here."""
    frame = None if any_frame else odom_frame
    return lambda goal: validate_goal(goal, frame)


@dataclass
class Inputs:
    """The runtime's input streams; ``subscribe`` binds them to zenoh keys."""

    scan: Stream[Scan]
    image: Stream[Image]
    odom: Stream[Odometry]
    goal: Stream[GoalPose]
    clock: Stream[ClockMsg]
    _subscribers: list[Any] = field(default_factory=list)
    # Converts and resizes images for the PEW model (None: images must be the spec's already).
    image_adapter: ImageAdapter | None = None
    tf: TfBuffer | None = None  # tf + tf_static (None: tf.enabled = false)

    @classmethod
    def create(cls, spec: Spec, config: RuntimeConfig, clock: Clock) -> Inputs:
        # Sensor streams refuse reordered and duplicated stamps within their watchdog timeout
        # (see Stream). Goals may legitimately repeat or carry an older stamp (a new position),
        # and the clock is only read in lockstep, where the bridge never reorders.
        wd, sensors = config.watchdog, config.sensors
        tf = TfBuffer(config.tf.buffer_s) if config.tf.enabled else None
        mount_of = None
        if tf is not None:
            base = config.tf.base_frame

            def mount_of(frame: str) -> Mount | None:
                pose = tf.static_pose(base, frame) if frame else None
                return None if pose is None else Mount(pose.x, pose.y, pose.yaw)

        # Other lidar layouts are resampled in the callback (tens of us); images are converted
        # in the PEW tick (milliseconds for 640x480, never on the scan's callback thread), so
        # the callback only refuses the images that cannot be adapted. The lidar's mount comes
        # from the config or else from tf_static (base_link -> the scan's frame).
        scan_adapter = (
            ScanAdapter(spec.lidar, sensors.lidar_mount(), mount_of) if sensors.adapt else None
        )
        image_adapter = ImageAdapter(spec.camera) if sensors.adapt else None
        image_check = image_adapter.problems if image_adapter else lambda m: validate_image(m, spec)
        return cls(
            scan=Stream(
                "scan",
                Scan,
                clock,
                lambda m: validate_scan(m, spec),
                wd.scan_timeout_s,
                adapt=scan_adapter,
            ),
            image=Stream("image", Image, clock, image_check, wd.image_timeout_s),
            odom=Stream(
                "odom", Odometry, clock, lambda m: validate_odometry(m, spec), wd.odom_timeout_s
            ),
            goal=Stream(
                "goal",
                GoalPose,
                clock,
                _goal_validator(config.navigation.odom_frame, tf is not None),
            ),
            clock=Stream("clock", ClockMsg, clock),
            image_adapter=image_adapter,
            tf=tf,
        )

    def __post_init__(self) -> None:
        self._counter = itertools.count(1)  # next() on it is atomic under the GIL
        self._tap: Callable[[str, Any], None] | None = None
        self._tap_lock = threading.Lock()
        for name, stream in self.streams().items():
            stream.arrival_order = self.arrival(name)

    def arrival(self, name: str) -> Callable[[Any], int]:
        """Stream ``name``'s arrival numbering. With a tap, the number and the tap's copy of
        the payload are taken under one lock, so the recording's order is the numbering."""
        count = self._counter.__next__

        def arrival(payload: Any) -> int:
            tap = self._tap
            if tap is None or payload is None:
                return count()
            with self._tap_lock:
                tap(name, payload)
                return count()

        return arrival

    def streams(self) -> dict[str, Stream[Any]]:
        return {s.name: s for s in (self.scan, self.image, self.odom, self.goal, self.clock)}

    def set_tap(self, tap: Callable[[str, bytes | bytearray | memoryview], None]) -> None:
        """Hand every input payload, as it arrives, to ``tap(topic, payload)`` (topic: scan,
        image, odom, goal, clock, tf, tf_static): a recording in the runtime's own order."""
        self._tap = tap

    def subscribe(self, session: zenoh.Session, k: Keys) -> None:
        for name, stream in self.streams().items():
            key = getattr(k, name)

            def on_sample(sample: zenoh.Sample, stream: Stream[Any] = stream) -> None:
                stream.offer_bytes(sample.payload.to_bytes())

            self._subscribers.append(session.declare_subscriber(key, on_sample))
        if self.tf is not None:
            tf_arrival = self.arrival
            for key, static in ((k.tf, False), (k.tf_static, True)):

                def on_tf(sample: zenoh.Sample, static: bool = static) -> None:
                    assert self.tf is not None
                    payload = sample.payload.to_bytes()
                    tf_arrival("tf_static" if static else "tf")(payload)  # numbered, recorded
                    self.tf.offer_bytes(payload, static)

                # tf_static publishers are transient-local in ROS: a late joiner asks for it
                # again via the bridge; here it simply arrives with the next republish.
                self._subscribers.append(session.declare_subscriber(key, on_tf))

    def close(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError:  # the session went first; nothing left to undeclare
                pass
        self._subscribers.clear()


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------

OUTPUT_TOPICS = ("cmd_wheels", "cmd_vel", "subgoal", "pew_values", "diagnostics")


class Outputs(Protocol):
    def put(self, topic: str, msg: Message) -> None: ...

    def close(self) -> None: ...


class ZenohOutputs:
    """One :class:`~pew_runtime.transport.Publisher` per output topic."""

    def __init__(self, session: zenoh.Session, k: Keys, graph: Graph | None = None) -> None:
        attach = graph.attachments if graph is not None else {}
        self._publishers = {
            t: Publisher(session, getattr(k, t), attachment=attach.get(t)) for t in OUTPUT_TOPICS
        }
        self._graph = graph  # rmw_zenoh layout: the liveliness tokens, gone on close

    def put(self, topic: str, msg: Message) -> None:
        self._publishers[topic].put(msg)

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.close()
            except zenoh.ZError:
                pass
        if self._graph is not None:
            self._graph.close()


# ----------------------------------------------------------------------------------------------
# Navigation state machine (pure; guarded by the runtime's lock)
# ----------------------------------------------------------------------------------------------


class NavState(StrEnum):
    IDLE = "idle"
    NAVIGATING = "navigating"
    ARRIVED = "arrived"
    FAILED = "failed"
    STALE = "stopped-stale"  # reported while navigating with stale inputs; never stored


@dataclass
class ActiveSubgoal:
    action: int
    xy: np.ndarray  # odom frame; for a rotation, where the turn started
    started: float  # runtime time (sim time in lockstep) of the decision
    rotation: RotationTask | None = None
    rotated: bool = False  # set by the LL when the turn is done

    @property
    def kind(self) -> str:
        return "grid" if self.rotation is None else "rotation"


class Navigator:
    """Goal, current subgoal and state; the runtime's threads call it under one lock."""

    def __init__(self, spec: Spec, contact_distance: float) -> None:
        self.spec = spec
        self.contact_distance = contact_distance
        self.state = NavState.IDLE
        self.reason = ""
        self.goal: np.ndarray | None = None
        self.goal_version = 0
        self.subgoal: ActiveSubgoal | None = None
        self.last_subgoal: ActiveSubgoal | None = None
        # A grid subgoal this far away cannot be the one the HL chose (at most ~1.6 m ahead):
        # the pose jumped (odometry reset, relocalisation, a teleport). Steering the LL towards
        # it, far outside what it was trained on, until the timeout would be blind; end it and
        # let the HL re-plan from the new pose instead.
        self.far_subgoal_m = 2.0 * max(math.hypot(x, y) for x, y in spec.subgoals.grid_points())
        self.counts = dict.fromkeys(
            (
                "goals",
                "decisions",
                "grid_decisions",
                "rotation_decisions",
                "reached",
                "rotated",
                "timed_out",
                "abandoned",
                "arrivals",
                "contacts",
            ),
            0,
        )

    def set_goal(self, xy: np.ndarray) -> None:
        self.goal = np.asarray(xy, dtype=np.float64)
        self.goal_version += 1
        self.state, self.reason, self.subgoal = NavState.NAVIGATING, "", None
        self.counts["goals"] += 1

    def fail(self, reason: str) -> None:
        if self.state == NavState.NAVIGATING:
            self.state, self.reason, self.subgoal = NavState.FAILED, reason, None

    def check_terminal(self, pose: np.ndarray, nearest: float) -> bool:
        """Arrival or contact (as in training, a collision ends the goal); True if it stopped.
        ``nearest``: the nearest cleaned range (``clean_ranges(...).min()``), m."""
        if self.state != NavState.NAVIGATING or self.goal is None:
            return False
        distance = math.hypot(self.goal[0] - pose[0], self.goal[1] - pose[1])
        if distance <= self.spec.control.goal_radius:
            self.state, self.reason, self.subgoal = NavState.ARRIVED, f"{distance:.2f} m", None
            self.counts["arrivals"] += 1
            return True
        if self.contact_distance > 0:
            if nearest < self.contact_distance:
                self.fail(f"contact: obstacle at {nearest:.2f} m")
                self.counts["contacts"] += 1
                return True
        return False

    def end_subgoal(self, pose: np.ndarray, now: float) -> str | None:
        """Why the current subgoal is over (reached, rotated, timed_out, abandoned: the pose
        jumped far from it), or None if not; an ended subgoal is cleared and counted."""
        outcome = self.subgoal_outcome(pose, now)
        if outcome is not None:
            self.counts[outcome] += 1
            self.subgoal = None
        return outcome

    def subgoal_outcome(self, pose: np.ndarray, now: float) -> str | None:
        """What :meth:`end_subgoal` would say, without ending anything."""
        sg = self.subgoal
        if sg is None:
            return None
        outcome = None
        distance = math.hypot(sg.xy[0] - pose[0], sg.xy[1] - pose[1])
        if sg.action == GOAL_ACTION:
            return None  # DWA drives to the goal itself: it ends with the goal, never before
        if sg.rotation is not None:
            outcome = "rotated" if sg.rotated else None
        elif distance <= self.spec.control.subgoal_radius:
            outcome = "reached"
        elif not distance <= self.far_subgoal_m:  # (a NaN distance too)
            outcome = "abandoned"
        # The tolerance makes "T seconds" mean T / period LL ticks in lockstep, as in training
        # (sim stamps are float sums: 8.2 - 0.2 comes out as 7.999999999999999).
        timeout = self.spec.control.subgoal_timeout_s - _SIM_EPS_S
        if outcome is None and now - sg.started >= timeout:
            outcome = "timed_out"
        return outcome

    def start_subgoal(self, subgoal: ActiveSubgoal) -> None:
        self.subgoal = self.last_subgoal = subgoal
        self.counts["decisions"] += 1
        self.counts[f"{subgoal.kind}_decisions"] += 1


def _pose(odom: Odometry) -> np.ndarray:
    return np.array([odom.x, odom.y, odom.yaw], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# The runtime
# ----------------------------------------------------------------------------------------------

_ZERO = (0.0, 0.0)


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
        clock: Clock | None = None,
    ) -> None:
        # The HL role decides the set: "hl" needs a PEW model, "hl-lidar" needs none.
        roles = LIDAR_ROLES if "hl-lidar" in models and "hl" not in models else ROLES
        if config.navigation.controller == "dwa":
            roles = DWA_ROLES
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
        # The LL observation, built in place; the pre-warm (which can overlap a claimed tick)
        # has its own. Ticks never overlap each other (loops: one claim at a time).
        self._ll_obs_buf = LLObservationBuffer(spec)
        self._prewarm_obs_buf = LLObservationBuffer(spec)
        # Stage timestamps of claimed LL ticks (loops.ll_trace_file; pew-nav bench --trace).
        self._tick_trace = TickTrace() if config.loops.ll_trace_file else None
        self._traced: TickTrace | None = None  # set while a claimed tick runs
        self.clock: Clock = clock or MonotonicClock()
        self.sim = config.sim.enabled
        loops, window = config.loops, config.loops.stats_window
        contact = config.navigation.contact_distance_m
        self.nav = Navigator(spec, spec.robot.body_radius if contact is None else contact)
        self._grid = grid_subgoals(spec)
        self._angles = rotation_angles(spec)

        ll_period = spec.control.ll_period_s
        pew_period = 1.0 / (loops.pew_rate_hz or spec.control.pew_rate_hz)
        hl_period = 1.0 / (loops.hl_rate_hz or spec.control.hl_rate_hz)
        align = Alignment(inputs.scan.valid_trigger, loops.align_early_s, loops.align_slack_s)
        self.ll_loop = RateLoop("ll", ll_period, self.clock, alignment=align, window=window)
        # The other loops tick midway between scans, never on top of the scan's callback.
        scans = inputs.scan.valid_trigger
        between = Between(scans, 1.0 / spec.lidar.rate_hz) if loops.between_scans else None
        kw = {"between": between, "window": window}
        self.pew_loop = RateLoop("pew", pew_period, self.clock, **kw)
        self.hl_loop = RateLoop("hl", hl_period, self.clock, **kw)
        self.watchdog_loop = RateLoop("watchdog", ll_period, self.clock, **kw)
        self.diagnostics_loop = RateLoop(
            "diagnostics", 1.0 / loops.diagnostics_rate_hz, self.clock, **kw
        )
        self._pew_schedule, self._hl_schedule = SimSchedule(pew_period), SimSchedule(hl_period)

        self.inference = {role: RollingStats(window) for role in ROLES}
        self.data_age = RollingStats(window)
        self.counts = dict.fromkeys(
            (
                "commands",
                "zero_commands",
                "goal_repeats",
                "goals_waiting_for_tf",
                "stale_stops",
                "ll_ticks_without_new_scan",
                "scans_skipped",
                "images_skipped",
                "pew_skipped",
                "hl_waiting_for_pew",
                "stalls",
                "errors",
                "sim_steps",
                "sim_odom_unsynced",
                "sim_undecodable_scans",
                "sim_image_unsynced",
                "prewarm_errors",
                "unencodable_stamps",
            ),
            0,
        )
        self.last_error = ""
        self.stale_reason = "no valid scan yet"
        self._lock = threading.Lock()  # navigation state and PEW values
        self._cmd_lock = threading.Lock()  # cmd_wheels order, and nothing after the final zero
        self._pew: tuple[np.ndarray, float] | None = None  # values (9, 5) and when computed
        self._goal_seq = 0
        self._goal_key: tuple[float, float, float, str] | None = None
        # The goal waiting for its transform (counted once, however often it is re-sent).
        self._goal_waiting: tuple[float, float, float, str] | None = None
        self._goal_frame = ""  # the frame the current goal was given in
        self._goal_raw = (0.0, 0.0)  # its position there
        self.goal_problem = ""  # why the newest goal is not taken yet ('' if it is)
        self._ll_scan_seq = 0
        self._pew_image_seq = 0
        self._last_cmd_time = self.clock.now()
        self._last_stamp = 0.0
        self._good_stamp = 0.0  # the newest stamp a command carried (lockstep's fallback)
        self._sim_consumed = 0
        self._sim_zeroed_at = -math.inf
        self._sim_first_clock: float | None = None
        self._sim_image_stamps: list[float] = []
        self._sim_scan_order = 0  # arrival index of the scan the current step answers
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False

    # ------------------------------------------------------------------------ time and data
    def _age(self, sample: Sample[Any], now: float) -> float:
        # Lockstep: message stamps are the sim time line; real time: arrival on our clock
        # (a robot's clock may be offset from ours, so its stamps are not ages).
        return now - (sample.value.stamp if self.sim else sample.received)

    def _inputs_now(self, now: float) -> tuple[Sample[Scan] | None, Sample[Odometry] | None, str]:
        """Newest valid scan and odometry, and why they cannot be used ('' if they can)."""
        wd = self.config.watchdog
        scan, odom = self.inputs.scan.latest(), self.inputs.odom.latest()
        problem = ""
        if scan is None:
            problem = "no valid scan yet"
        elif (age := self._age(scan, now)) > wd.scan_timeout_s:
            problem = f"scan {age:.2f} s old"
        if odom is None:
            problem = problem or "no valid odometry yet"
        elif (age := self._age(odom, now)) > wd.odom_timeout_s:
            problem = problem or f"odometry {age:.2f} s old"
        return scan, odom, problem

    def _poll_goal(self, now: float | None = None) -> bool:
        """Take a new goal_pose (caller holds the lock); a new goal replaces the old one.

        A goal is new when its stamp or position changes: the sim bridge re-sends the
        episode's goal every second (with its original stamp) for runtimes started late, and
        a repeat must not restart navigation or throw away the current subgoal.

        In lockstep a goal stamped after ``now`` (the step's scan) waits for its step: the
        bridge stamps an episode's goal with the episode's first scan, and a reset can land
        while the last scan of the previous episode is being answered; taking the goal then
        would plan the new episode's first subgoal from the old episode's pose.
        """
        goal = self.inputs.goal.latest()
        if goal is None or goal.seq == self._goal_seq:
            self._follow_goal_frame()
            return False
        if self.sim and now is not None and goal.value.stamp > now + _SIM_EPS_S:
            return False
        if self.sim and goal.order > self._sim_scan_order:
            return False  # arrived after this step's scan: the next step takes it
        key = (goal.value.stamp, goal.value.x, goal.value.y, goal.value.frame_id)
        if key == self._goal_key:
            self._goal_seq = goal.seq
            self.counts["goal_repeats"] += 1
            return False
        xy = self._goal_in_odom(goal.value)
        if xy is None:
            # Not consumed: every tick tries again, so the goal is taken the moment its
            # transform appears. Counted once per goal.
            if self._goal_waiting != key:  # (a repeat of the same goal is the same goal)
                self._goal_waiting = key
                self.counts["goals_waiting_for_tf"] += 1
            return False
        self._goal_seq, self._goal_key, self.goal_problem = goal.seq, key, ""
        self._goal_frame = goal.value.frame_id
        self._goal_raw = (goal.value.x, goal.value.y)
        self.nav.set_goal(xy)
        return True

    def _goal_in_odom(self, goal: GoalPose) -> np.ndarray | None:
        """The goal in the odometry frame, through TF if it was given in another frame; None
        (and the reason in ``goal_problem``) while no transform links the two."""
        odom = self.config.navigation.odom_frame
        if goal.frame_id in ("", odom):
            return np.array([goal.x, goal.y])
        tf = self.inputs.tf
        pose = None if tf is None else tf.lookup(odom, goal.frame_id)
        if pose is None:
            self.goal_problem = (
                f"goal in frame {goal.frame_id!r}: no transform to {odom!r} yet; waiting for tf"
            )
            return None
        return np.array(pose.apply(goal.x, goal.y))

    def _follow_goal_frame(self) -> None:
        """A goal given in a frame that moves against odom (map -> odom, as localisation
        corrects drift) follows it: the same map point, at the newest transform."""
        if self._goal_frame in ("", self.config.navigation.odom_frame) or self.nav.goal is None:
            return
        if self.nav.state != NavState.NAVIGATING or self.inputs.tf is None:
            return
        pose = self.inputs.tf.lookup(self.config.navigation.odom_frame, self._goal_frame)
        if pose is not None:
            self.nav.goal[:] = pose.apply(*self._goal_raw)

    def _infer(self, role: str, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        t0 = time.perf_counter()
        out = self.models[self.hl_role if role == "hl" else role].run(**inputs)
        self.inference[role].add(time.perf_counter() - t0)
        return out

    # ------------------------------------------------------------------------------- output
    def _publish_wheels(self, stamp: float, wheels: tuple[float, float]) -> None:
        left, right = wheels
        with self._cmd_lock:
            if self._closed:
                return  # after the final zero nothing else may reach the wheels
            nav = self.config.navigation
            if nav.cmd_wheels:
                stamp = self._put_stamped(
                    "cmd_wheels", lambda t: WheelCommand(stamp=t, left=left, right=right), stamp
                )
            if nav.cmd_vel != "off":
                # Zero wheels give exactly 0.0 here too, so every stop zeroes cmd_vel as well.
                v, w = (float(x) for x in wheels_to_body(np.array([left, right]), self.spec))
                if nav.cmd_vel == "twist":
                    self.outputs.put("cmd_vel", Twist(vx=v, wz=w))
                else:
                    frame = nav.cmd_vel_frame

                    def twist(t: float) -> TwistStamped:
                        return TwistStamped(stamp=t, vx=v, wz=w, frame_id=frame)

                    self._put_stamped("cmd_vel", twist, stamp)
            self._last_cmd_time = self.clock.now()
            self.counts["commands"] += 1
            self.counts["zero_commands"] += left == 0.0 and right == 0.0

    def _put_stamped(self, topic: str, make: Callable[[float], Message], stamp: float) -> float:
        """Publish ``make(stamp)``; returns the stamp it went out with. A stamp no Time can carry
        (inputs refuse those, but no command, and above all no zero, may ever depend on an
        input's stamp) is replaced by our own clock: the last good stamp in lockstep."""
        try:
            self.outputs.put(topic, make(stamp))
            self._good_stamp = stamp
            return stamp
        except EncodeError:
            self.counts["unencodable_stamps"] += 1
            fallback = self._good_stamp if self.sim else time.time()
            self.outputs.put(topic, make(fallback))
            return fallback

    def _fault(self, where: str, exc: BaseException, *, stop_robot: bool) -> None:
        """Count an error; for the LL/HL also stop (fail the goal) and command zero."""
        self.counts["errors"] += 1
        self.last_error = f"{where}: {type(exc).__name__}: {exc}"
        if not stop_robot:
            return
        with self._lock:
            self.nav.fail(f"error in {where}: {exc}")
        try:
            self._publish_wheels(self._last_stamp, _ZERO)
        except Exception as publish_exc:  # the session is gone; nothing more can be sent
            self.last_error += f" (and zero command failed: {publish_exc})"

    def _guarded(
        self, where: str, fn: Callable[[float], None], now: float, stop_robot: bool
    ) -> None:
        try:
            fn(now)
        except Exception as exc:  # a loop must survive anything its inputs or models do
            self._fault(where, exc, stop_robot=stop_robot)

    # ------------------------------------------------------------------------------ LL tick
    def ll_tick(self, now: float, stamp: float | None = None) -> None:
        """One control period: a wheel command from the newest valid scan and odometry.

        ``stamp`` is the scan stamp to answer (lockstep); by default the newest valid scan's.
        """
        scan, odom, problem = self._inputs_now(now)
        new_scan = scan is not None and scan.seq != self._ll_scan_seq
        if new_scan and scan is not None:
            self.counts["scans_skipped"] += max(0, scan.seq - self._ll_scan_seq - 1)
        else:
            self.counts["ll_ticks_without_new_scan"] += 1
        if stamp is None:
            stamp = scan.value.stamp if scan is not None else self._last_stamp
        self._last_stamp = stamp
        subgoal = None
        # The observation's beams and the nearest range for the contact check, in one pass
        # outside the lock.
        buf = self._ll_obs_buf
        nearest = None if problem or scan is None else buf.set_scan(scan.value.ranges)
        with self._lock:
            self._poll_goal(now)
            if problem and not self.stale_reason:
                self.counts["stale_stops"] += self.nav.state == NavState.NAVIGATING
            self.stale_reason = problem
            if nearest is not None and self.nav.state == NavState.NAVIGATING:
                assert odom is not None
                o = odom.value
                if not self.nav.check_terminal((o.x, o.y, o.yaw), nearest):
                    subgoal = self.nav.subgoal
        wheels = _ZERO
        if trace := self._traced:
            trace.mark(CHECKED)
        if subgoal is not None:
            assert odom is not None
            wheels = self._ll_command(subgoal, buf, odom.value)
        self._publish_wheels(stamp, wheels)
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
                return _ZERO  # turned; the HL picks the next subgoal at its next tick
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
        decode, contact check, observation, network and encode as the tick, nothing published
        or changed. On a shared or power-saving CPU the caches go cold within milliseconds of
        idling, and a cold tick costs several times a warm one (docs/bench.md). Returns whether
        the next tick will run the LL network (False: nothing worth keeping warm). Never raises."""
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
            self.counts["prewarm_errors"] += 1
            self.last_error = f"ll prewarm: {type(exc).__name__}: {exc}"
            return False

    def _on_scan_arrival(self, arrival: float) -> None:
        """A scan arrived (zenoh's callback thread): run the LL tick here, now, if its window
        is open (see loops: claims). Saves the hand-over to the LL thread, which was most of
        the runtime's share of scan -> command and its p99 jitter. Never raises: this runs
        inside zenoh's callback."""
        try:
            tick = self.ll_loop.claim(arrival)
        except Exception as exc:
            self._fault("ll claim", exc, stop_robot=True)
            return
        if tick is None:
            return
        trace = self._tick_trace
        if trace is not None:
            trace.mark(CLAIMED)
            self._traced = trace
        try:
            self._guarded("ll", self.ll_tick, self.clock.now(), True)
        finally:
            self._traced = None
            self.ll_loop.finish(tick)
        if trace is not None:
            trace.commit(self._last_stamp)

    def ll_iteration(self) -> bool:
        """Wait for the next LL tick and run it; False once stopped."""
        tick = self.ll_loop.wait()
        if tick is None:
            return False
        try:
            self._guarded("ll", self.ll_tick, self.clock.now(), True)
        finally:
            self.ll_loop.finish(tick)
        return True

    # ----------------------------------------------------------------------------- PEW tick
    def pew_tick(self, now: float) -> None:
        if not self.uses_pew:
            return  # an hl-lidar set: nothing to perceive
        image, scan = self.inputs.image.latest(), self.inputs.scan.latest()
        wd = self.config.watchdog
        if image is None or self._age(image, now) > wd.image_timeout_s:
            self.counts["pew_skipped"] += 1
            return
        if scan is None or self._age(scan, now) > wd.scan_timeout_s:
            self.counts["pew_skipped"] += 1
            return
        if self._pew_image_seq:
            self.counts["images_skipped"] += max(0, image.seq - self._pew_image_seq - 1)
        self._pew_image_seq = image.seq
        occupancy = occupancy_view(scan.value.ranges, self.spec.lidar, self.spec.occupancy)
        adapter = self.inputs.image_adapter
        data = adapter.rgb(image.value) if adapter else np.ascontiguousarray(image.value.data)
        rgb = data[None]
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
        scan, odom, problem = self._inputs_now(now)
        with self._lock:
            self._poll_goal(now)
            if problem or self.nav.state != NavState.NAVIGATING or self.nav.goal is None:
                return
            assert scan is not None and odom is not None
            pose = _pose(odom.value)
            if self.nav.check_terminal(
                pose, float(clean_ranges(scan.value.ranges, self.lidar).min())
            ):
                return
            self.nav.end_subgoal(pose, now)
            if self.nav.subgoal is not None:
                return
            stale = self._pew is None or now - self._pew[1] > self.config.navigation.pew_max_age_s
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
        action = int(np.asarray(self._infer("hl", obs=obs)["action"]).reshape(-1)[0])
        n_grid = self.spec.subgoals.n_grid
        if not 0 <= action < self.spec.subgoals.n_actions:
            raise ValueError(f"HL model chose action {action}, outside the action space")
        if action < n_grid:
            xy = to_world_frame(pose, self._grid[action][None])[0]
            subgoal = ActiveSubgoal(action, xy, now)
        else:
            turn = RotationTask(float(pose[2]), float(self._angles[action - n_grid]), self.spec)
            subgoal = ActiveSubgoal(action, pose[:2].copy(), now, rotation=turn)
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
        if now - self._last_cmd_time > self.config.watchdog.stall_timeout_s:
            self.counts["stalls"] += 1
            self._publish_wheels(self._last_stamp, _ZERO)

    # ----------------------------------------------------------------------------- lockstep
    def sim_step(self, wait_s: float = 0.1) -> bool:
        """Handle the next scan in lockstep (or, with none within ``wait_s``, the sim-time
        watchdog). Returns False once stopped."""
        arrival = self.inputs.scan.wait_arrival(self._sim_consumed, self.clock.now() + wait_s)
        if self._stop.is_set():
            return False
        if arrival is None:
            self._guarded("sim watchdog", self._sim_watchdog, 0.0, True)
            return True
        self._sim_consumed = self.inputs.scan.arrivals
        scan = self.inputs.scan.last_decoded
        if scan is None:  # garbage with no stamp to answer
            self.counts["sim_undecodable_scans"] += 1
            return True
        if validate_stamp(scan.stamp):  # no Time can carry it: answer zero, sim time stays put
            self.counts["unencodable_stamps"] += 1
            self._publish_wheels(self._good_stamp, _ZERO)
            return True
        now = scan.stamp
        self._last_stamp = now  # so that even a fault's zero command answers this scan
        self.counts["sim_steps"] += 1
        sync_until = self.clock.now() + self.config.sim.sync_timeout_s
        # The bridge publishes a step's odometry (and image) before its scan; wait for them in
        # case they travel slower, so what a step sees never depends on arrival timing.
        if self.inputs.odom.arrivals and not self.inputs.odom.wait_valid(
            lambda s: s.value.stamp >= now - 1e-9, sync_until
        ):
            self.counts["sim_odom_unsynced"] += 1
        self._sim_note_image()
        # A goal counts for this step only if it arrived before the step's scan: what a step
        # does is then a function of the arrival order alone (replays reproduce it), not of
        # whether a goal slipped in while the step was under way.
        self._sim_scan_order = self.inputs.scan.last_order
        with self._lock:
            new_goal = self._poll_goal(now)
        if new_goal:
            # Phase PEW and HL to the goal's first step, so an episode replayed from the same
            # start gets its decisions at the same steps (and PEW values of this episode).
            self._pew_schedule.restart()
            self._hl_schedule.restart()
        if self.config.sim.decisions == "subgoal-end":
            # As the training env decides: the moment a subgoal ends, PEW on this step's image
            # and scan, then the HL, then the LL on the new subgoal, all in this one step.
            if self._sim_decision_due(now):
                if self.uses_pew:
                    self._sim_wait_image(now, sync_until)
                    self._guarded("pew", self.pew_tick, now, False)
                self._guarded("hl", self.hl_tick, now, True)
        else:
            if self._pew_schedule.due(now) and self.uses_pew:
                self._sim_wait_image(now, sync_until)
                self._guarded("pew", self.pew_tick, now, False)
            if self._hl_schedule.due(now):
                self._guarded("hl", self.hl_tick, now, True)
        try:
            self.ll_tick(now, stamp=scan.stamp)
        except Exception as exc:
            self._fault("ll", exc, stop_robot=True)
        return True

    def _sim_wait_image(self, now: float, until: float) -> None:
        """Wait for the image of the current camera period. A bridge with
        ``--camera-every-step`` (seen as images one LL period apart) sends one every step: then
        wait for this step's own image, since it can arrive after the scan (measured: PEW on
        the previous step's image, turned 0.1 s away, sent an episode another way)."""
        if not self.inputs.image.arrivals:
            return
        seen = self._sim_image_stamps
        every_step = len(seen) == 2 and seen[1] - seen[0] <= self.spec.control.ll_period_s + 1e-6
        if every_step:
            earliest = now - _SIM_EPS_S
        else:
            earliest = now - 1.0 / self.spec.camera.rate_hz + 1e-9
        if not self.inputs.image.wait_valid(lambda s: s.value.stamp >= earliest, until):
            self.counts["sim_image_unsynced"] += 1

    def _sim_note_image(self) -> None:
        """Keep the last two image stamps seen at steps, to tell the bridge's camera cadence."""
        image = self.inputs.image.latest()
        if image is not None and (
            not self._sim_image_stamps or image.value.stamp != self._sim_image_stamps[-1]
        ):
            self._sim_image_stamps = [*self._sim_image_stamps[-1:], image.value.stamp]

    def _sim_decision_due(self, now: float) -> bool:
        """``sim.decisions = "subgoal-end"``: navigating with no subgoal, or the current one
        has just ended. A turn ends at the step whose yaw is within tolerance (the env checks
        it before moving); ``RotationTask.command`` changes nothing when called again at the
        same yaw, so the LL's own call in this step agrees with this one."""
        _, odom, problem = self._inputs_now(now)
        with self._lock:
            nav = self.nav
            if problem or nav.state != NavState.NAVIGATING or nav.goal is None:
                return False
            sg = nav.subgoal
            if sg is None:
                return True
            assert odom is not None
            pose = _pose(odom.value)
            if sg.rotation is not None and not sg.rotated:
                _, sg.rotated = sg.rotation.command(float(pose[2]))
            return nav.subgoal_outcome(pose, now) is not None

    def _sim_watchdog(self, _: float) -> None:
        """No scan for a while: stop if sim time (the clock topic) ran past the timeouts, which
        only happens when the bridge runs free instead of waiting for our answers."""
        clock = self.inputs.clock.latest()
        if clock is None or clock.value.stamp <= self._sim_zeroed_at:
            return
        now = clock.value.stamp
        if self._sim_first_clock is None:
            self._sim_first_clock = now
        _, _, problem = self._inputs_now(now)
        never = problem.startswith("no valid")
        timeout = min(self.config.watchdog.scan_timeout_s, self.config.watchdog.odom_timeout_s)
        if never and now - self._sim_first_clock <= timeout:
            return  # the bridge has not sent its first step yet
        if problem:
            self._sim_zeroed_at = now
            with self._lock:
                self.stale_reason = problem
            self._publish_wheels(self._last_stamp, _ZERO)

    # ------------------------------------------------------------------------- diagnostics
    def state(self) -> NavState:
        """idle, navigating, arrived, failed, or stopped-stale (navigating, inputs stale)."""
        with self._lock:
            return self._state_locked()

    def snapshot(self) -> dict[str, Any]:
        """Everything diagnostics report, as numbers (seconds, counts)."""
        with self._lock:
            nav = self.nav
            sg = nav.subgoal or nav.last_subgoal
            navigation: dict[str, Any] = {
                "state": str(self._state_locked()),
                "reason": nav.reason
                or (self.stale_reason if nav.goal is not None else "")
                or self.goal_problem,
                **nav.counts,
                "goal": None if nav.goal is None else tuple(float(v) for v in nav.goal),
                "subgoal_action": None if sg is None else sg.action,
                "subgoal_kind": None if sg is None else sg.kind,
                "subgoal_active": nav.subgoal is not None,
                "pew_age_s": math.nan if self._pew is None else self._now() - self._pew[1],
                "goal_frame": self._goal_frame,
                "goal_problem": self.goal_problem,
            }
            if sg is not None and sg.rotation is not None:
                navigation["subgoal_rotation_rad"] = sg.rotation.relative
        loops = [self.ll_loop, self.pew_loop, self.hl_loop] if not self.sim else []
        return {
            "navigation": navigation,
            "loops": {loop.name: loop.stats() for loop in loops},
            "inference": {
                role: (s.percentile(50), s.percentile(99)) for role, s in self.inference.items()
            },
            "data_age": (self.data_age.percentile(50), self.data_age.percentile(99)),
            "inputs": {name: s.counts() for name, s in self.inputs.streams().items()},
            "last_problem": {n: s.last_problem for n, s in self.inputs.streams().items()},
            "counts": dict(self.counts),
            "tf": {} if self.inputs.tf is None else self.inputs.tf.counts(),
            "last_error": self.last_error,
            "sim": {
                "enabled": self.sim,
                "pew_ticks": self._pew_schedule.ticks,
                "hl_ticks": self._hl_schedule.ticks,
            },
        }

    def _state_locked(self) -> NavState:
        state = self.nav.state
        return NavState.STALE if state == NavState.NAVIGATING and self.stale_reason else state

    def _now(self) -> float:
        if not self.sim:
            return self.clock.now()
        clock = self.inputs.clock.latest()
        return clock.value.stamp if clock is not None else self._last_stamp

    def diagnostics_message(self) -> Diagnostics:
        snap = self.snapshot()
        nav = snap["navigation"]
        state = nav["state"]
        level = {
            NavState.FAILED.value: DiagnosticLevel.ERROR,
            NavState.STALE.value: DiagnosticLevel.WARN,
        }.get(state, DiagnosticLevel.OK)
        statuses = [
            DiagnosticStatus(
                name=DIAGNOSTIC_PREFIX + "navigation",
                level=level,
                message=state + (f": {nav['reason']}" if nav["reason"] else ""),
                values={k: _fmt(v) for k, v in nav.items()},
            )
        ]
        for name, stats in snap["loops"].items():
            target = 1.0 / stats.period_s
            values = {
                "rate_hz": _fmt(stats.rate_hz),
                "rate_5s_hz": _fmt(stats.rate_recent_hz),
                "target_hz": _fmt(target),
                "ticks": str(stats.ticks),
                "overruns": str(stats.overruns),
                "missed": str(stats.missed),
                "jitter_p50_ms": _ms(stats.jitter_p50_s),
                "jitter_p99_ms": _ms(stats.jitter_p99_s),
                "jitter_max_ms": _ms(stats.jitter_max_s),
                "work_p50_ms": _ms(stats.work_p50_s),
                "work_p99_ms": _ms(stats.work_p99_s),
            }
            if name == "ll":
                values["aligned_ticks"] = str(stats.aligned)
                values["data_age_p50_ms"] = _ms(snap["data_age"][0])
                values["data_age_p99_ms"] = _ms(snap["data_age"][1])
            # A loop off its rate by more than 5 % over the last 5 s (the LL was trained at
            # the spec's) warns, whatever the cause: starved CPU, a stuck thread.
            # (After 2 s of ticks: the first lock-on to the scans may shift one tick.)
            off_rate = not abs(stats.rate_recent_hz - target) <= RATE_WARN_FRACTION * target
            off_rate = off_rate and stats.ticks * stats.period_s >= 2.0
            warn = stats.overruns > 0 or off_rate
            message = f"{stats.rate_hz:.1f} Hz, {stats.overruns} overruns"
            if off_rate:
                message = f"rate {stats.rate_recent_hz:.2f} Hz over 5 s, target {target:.4g} Hz; "
                message += f"{stats.overruns} overruns"
            statuses.append(
                DiagnosticStatus(
                    name=f"{DIAGNOSTIC_PREFIX}{name} loop",
                    level=DiagnosticLevel.WARN if warn else DiagnosticLevel.OK,
                    message=message,
                    values=values,
                )
            )
        statuses.append(
            DiagnosticStatus(
                name=DIAGNOSTIC_PREFIX + "inference",
                values={
                    f"{role}_{q}_ms": _ms(v)
                    for role, (p50, p99) in snap["inference"].items()
                    for q, v in (("p50", p50), ("p99", p99))
                },
            )
        )
        inputs: dict[str, str] = {}
        bad = 0
        for name, counts in snap["inputs"].items():
            for key, value in counts.items():
                inputs[f"{name}_{key}"] = str(value)
            bad += counts["undecodable"] + counts["invalid"]
            if snap["last_problem"][name]:
                inputs[f"{name}_last_problem"] = snap["last_problem"][name]
        inputs.update({k: str(v) for k, v in snap["counts"].items()})
        inputs.update({f"tf_{k}": str(v) for k, v in snap["tf"].items()})
        if self.inputs.tf is not None and self.inputs.tf.last_problem:
            inputs["tf_last_problem"] = self.inputs.tf.last_problem
        if snap["last_error"]:
            inputs["last_error"] = snap["last_error"]
        statuses.append(
            DiagnosticStatus(
                name=DIAGNOSTIC_PREFIX + "inputs",
                level=DiagnosticLevel.WARN
                if bad or snap["counts"]["errors"]
                else DiagnosticLevel.OK,
                message=f"{bad} bad messages, {snap['counts']['errors']} errors",
                values=inputs,
            )
        )
        stamp = self._now() if self.sim else time.time()
        return Diagnostics(stamp=max(0.0, stamp), status=statuses)

    def diagnostics_tick(self, _: float) -> None:
        self.outputs.put("diagnostics", self.diagnostics_message())

    # --------------------------------------------------------------------------- lifecycle
    def _thread(self, name: str, body: Callable[[], None]) -> None:
        t = threading.Thread(target=body, name=f"pew-{name}", daemon=True)
        self._threads.append(t)
        t.start()

    def _loop_body(
        self,
        loop: RateLoop,
        fn: Callable[[float], None],
        stop_robot: bool,
        nice: int = 0,
        cpus: tuple[int, ...] = (),
    ) -> Callable[[], None]:
        def body() -> None:
            if nice:
                _lower_thread_priority(nice)
            if cpus:
                try:
                    os.sched_setaffinity(0, cpus)  # from inside a thread: that thread only
                except (AttributeError, OSError) as exc:  # run_cli refuses bad CPUs up front
                    self._fault(f"{loop.name} cpus", exc, stop_robot=False)
            while (tick := loop.wait()) is not None:
                try:
                    self._guarded(loop.name, fn, tick.start, stop_robot)
                finally:
                    loop.finish(tick)

        return body

    def start(self) -> None:
        if self._started:
            raise RuntimeError("runtime already started")
        self._started = True
        self._last_cmd_time = self.clock.now()
        if self.sim:
            self._thread("sim", self._run_sim)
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
            self._thread("ll", ll_body)
            pew_cpus = self.config.loops.pew_cpus
            pew = self._loop_body(
                self.pew_loop, self.pew_tick, False, nice=BACKGROUND_NICE, cpus=pew_cpus
            )
            self._thread("pew", pew)
            self._thread("hl", self._loop_body(self.hl_loop, self.hl_tick, True))
            watchdog = self._loop_body(self.watchdog_loop, self.watchdog_tick, False)
            self._thread("watchdog", watchdog)
        diagnostics = self._loop_body(
            self.diagnostics_loop, self.diagnostics_tick, False, nice=BACKGROUND_NICE
        )
        self._thread("diagnostics", diagnostics)

    def _run_sim(self) -> None:
        while self.sim_step():
            pass

    def stop(self, join_timeout_s: float = 2.0) -> None:
        """Stop every loop, then send the final zero command (the last message published)."""
        if self._closed:
            return
        self._stop.set()
        self.inputs.scan.on_arrival = None
        for loop in (self.ll_loop, self.pew_loop, self.hl_loop, self.watchdog_loop):
            loop.stop()
        self.diagnostics_loop.stop()
        deadline = time.monotonic() + join_timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        self.inputs.close()
        if self._tick_trace is not None:
            try:
                self._tick_trace.save(self.config.loops.ll_trace_file)
            except OSError as exc:  # the trace is a measurement aid; the stop must go on
                self.last_error = f"ll trace: {exc}"
        try:
            self._publish_wheels(self._last_stamp, _ZERO)
        finally:
            with self._cmd_lock:
                self._closed = True
            self.outputs.close()

    @property
    def stopped(self) -> bool:
        return self._closed

    @property
    def alive(self) -> bool:
        """False if a loop thread died (it should not: loops catch everything)."""
        return all(t.is_alive() for t in self._threads)

    def __enter__(self) -> Runtime:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value (Linux: per thread; elsewhere a no-op).

    With one intra-op thread onnxruntime runs the PEW model in the calling thread, for
    milliseconds; at a higher nice value the scheduler lets the LL tick (zenoh's callback
    thread, the LL thread) preempt it at once instead of after its time slice. Lowering one's
    own priority needs no privileges.
    """
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    except (AttributeError, OSError):
        pass


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, tuple):
        return ", ".join(_fmt(v) for v in value)
    return "" if value is None else str(value)


def _ms(seconds: float) -> str:
    return "nan" if math.isnan(seconds) else f"{seconds * 1e3:.3f}"


def zenoh_runtime(
    session: zenoh.Session,
    models: Mapping[str, ModelLike],
    spec: Spec,
    config: RuntimeConfig,
    *,
    clock: Clock | None = None,
    tap: Callable[[str, bytes | bytearray | memoryview], None] | None = None,
) -> Runtime:
    """A runtime bound to ``session`` under ``config.namespace`` (not started yet); ``tap``
    gets every input payload as it arrives (``Inputs.set_tap``; ``pew-nav run --record``)."""
    clock = clock or MonotonicClock()
    k = config.keys()
    inputs = Inputs.create(spec, config, clock)
    if tap is not None:
        inputs.set_tap(tap)
    if config.zenoh.key_layout == "rmw_zenoh":
        k_in, k_out, graph = _rmw_zenoh_layout(session, config, k)
        outputs = ZenohOutputs(session, k_out, graph)
        inputs.subscribe(session, k_in)
        return Runtime(models, inputs, outputs, spec, config, clock=clock)
    outputs = ZenohOutputs(session, k)
    inputs.subscribe(session, k)
    return Runtime(models, inputs, outputs, spec, config, clock=clock)


def _rmw_zenoh_layout(session: zenoh.Session, config: RuntimeConfig, k: Keys) -> tuple[Any, ...]:
    """Input keys (any type hash), output keys (ours) and the liveliness tokens."""
    nav = config.navigation
    cmd_vel = {"twist": Twist.ROS_TYPE, "twist-stamped": TwistStamped.ROS_TYPE}.get(nav.cmd_vel)
    inputs = {r: TOPICS[r][1].ROS_TYPE for r in ("scan", "image", "odom", "goal", "clock")}
    if config.tf.enabled:
        inputs |= {r: TFMessage.ROS_TYPE for r in ("tf", "tf_static")}
    outputs = {r: TOPICS[r][1].ROS_TYPE for r in ("subgoal", "pew_values", "diagnostics")}
    if nav.cmd_wheels:
        outputs["cmd_wheels"] = WheelCommand.ROS_TYPE
    if cmd_vel is not None:
        outputs["cmd_vel"] = cmd_vel
    z = config.zenoh
    # Publishers a config leaves unused keep a key nobody reads, and no token.
    all_out = {**outputs, "cmd_wheels": WheelCommand.ROS_TYPE, "cmd_vel": cmd_vel or Twist.ROS_TYPE}
    k_in = rmw_keys(k, z.domain_id, inputs, any_hash=True)
    k_out = rmw_keys(k, z.domain_id, all_out, any_hash=False)
    node = RmwNode(
        z.domain_id, str(session.zid()), z.node_name, "/" + k.namespace if k.namespace else ""
    )
    graph = Graph(
        session,
        node,
        {r: ("/" + getattr(k, r), t) for r, t in inputs.items()},
        {r: ("/" + getattr(k, r), t) for r, t in outputs.items()},
    )
    return k_in, k_out, graph

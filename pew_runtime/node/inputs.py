"""The runtime's input streams: the newest valid sample per topic, with counts of what was refused.

No transport here: :mod:`pew_runtime.node.zenoh_runtime` binds the streams to zenoh subscribers;
tests and replays ``offer`` messages or payloads directly.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from pew_runtime.contract.spec import Spec
from pew_runtime.node.camera import compressed_check
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.loops import TimeSource
from pew_runtime.node.sensor_adapt import AdaptError, ImageAdapter, Mount, ScanAdapter
from pew_runtime.node.tf_buffer import TfBuffer
from pew_runtime.node.tick_trace import DECODED, STORED, TickTrace
from pew_runtime.wire.codec import decode
from pew_runtime.wire.types import (
    Clock,
    CompressedImage,
    DecodeError,
    GoalPose,
    Image,
    Odometry,
    Scan,
)
from pew_runtime.wire.validate import (
    validate_goal,
    validate_image,
    validate_odometry,
    validate_scan,
    validate_stamp,
)

M = TypeVar("M")
MAX_SOURCES = 16  # publishers whose order a stream keeps (least recently heard dropped first)


@dataclass(frozen=True)
class Sample(Generic[M]):
    value: M
    received: float  # runtime clock seconds when it arrived
    seq: int  # 1 for the first valid sample, +1 for each after
    order: int = 0  # arrival index across all streams of one Inputs (Stream.arrival_order)


@dataclass
class _TimeLine:
    """A stream's time line: stamp minus arrival of its publisher's samples, that publisher,
    and when it last sent a valid one."""

    offset: float
    source: str
    last: float


# Odometry, goals and the clock are a few hundred bytes (frame names at most 256 characters):
# anything far longer is refused before decoding, so a peer's 4 MB goal costs no decode and
# is never held as the stream's last message.
SMALL_MESSAGE_BYTES = 65536
CLOCK_MESSAGE_BYTES = 4096


def _no_order(_: Any) -> int:
    return 0


class Stream(Generic[M]):
    """Keep the newest valid sample of one topic; count undecodable and invalid ones.

    Decoding and validation run in zenoh's callback (cheap enough for it:
    ``benchmarks/bench_cold_tick.py`` times both) so every bad message is counted when it
    arrives, and a bad one never replaces the last good one. Only valid samples pace a loop
    aligned to this stream (:attr:`valid_trigger`, ``on_arrival``): bad ones, at any rate,
    neither start nor re-phase an LL tick (junk at 40-100 Hz next to the scans would otherwise
    pull the LL above its rate: docs/results.md, "The LL rate under floods and odd lidars").
    Lockstep still answers every arrival (``arrivals``, ``wait_arrival``, ``last_decoded``).

    Time lines, per source and against the runtime's clock. With ``reorder_window_s`` a
    stamped sample is checked against the stream's *time line*: the offset of stamps from the
    runtime's clock (stamp minus arrival), set by the publisher that started the line and
    followed as it drifts. With ``stamp_window_s`` a sample whose offset is further than that
    from the line's is refused (``off_time_line``, counted as invalid) and touches nothing: a
    peer stamping one hour ahead can neither be acted on nor make later sane data look old.
    Order is kept per publisher (``source``: the rmw_zenoh attachment's GID, or zenoh's source
    info; one anonymous source where a sample carries neither): a stamp no newer than the newest
    valid one *of its own publisher* (delivered out of order, or a duplicate) is refused
    (``out_of_order``), since ages are arrival times and acting on it would act on old data as
    if it were fresh; another publisher's stamps never refuse it.

    Once the line's publisher has sent nothing valid for ``reorder_window_s``, a sample off the
    line, or one that goes back on its publisher's stamps, or one from another publisher starts
    a *new time line* (a restarted sim bridge stamps from 0 again; a driver restarted; a clock
    stepped): every publisher's order is forgotten, :attr:`time_lines` counts it and
    :attr:`line_start_order` holds that sample's arrival number (the runtime clears the goal on
    a new odometry line), so a stream never stays refused for longer than the window.
    """

    def __init__(
        self,
        name: str,
        kind: type[M],
        clock: TimeSource,
        validate: Callable[[M], list[str]] | None = None,
        reorder_window_s: float | None = None,
        adapt: Callable[[M], M] | None = None,
        stamp_window_s: float | None = None,
        max_bytes: int | None = None,
    ) -> None:
        self.name, self.kind, self._clock, self._validate = name, kind, clock, validate
        # A payload longer than this is refused before it is decoded (None: any length).
        self._max_bytes = max_bytes
        # Brings another sensor layout to the spec's before validation (sensor_adapt); raises
        # AdaptError when it cannot, which makes the message invalid with that reason.
        self._adapt = adapt
        self._reorder_window_s = reorder_window_s
        self._stamp_window_s = stamp_window_s
        self.out_of_order = 0
        self.off_time_line = 0
        self._line: _TimeLine | None = None
        # source -> (newest valid stamp, when it arrived); sources are wire data: bounded, LRU.
        self._sources: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self.time_lines = 0  # new time lines after the first
        self.line_start_order = 0  # arrival number of the sample that started the newest line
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
        # The newest valid sample's payload (the LL pre-warm decodes it again: a warm-up on the
        # kind of bytes the next tick decodes, never on junk).
        self.last_payload: bytes | bytearray | memoryview | None = None
        self.trace: TickTrace | None = None  # stage timestamps (loops.ll_trace_file)
        # Shared by the streams of one Inputs (``Inputs.arrival``): every arrival, good or
        # bad, takes the next number, so lockstep can order a goal against the scan of a step
        # (Runtime.sim_step), and a recorder given the payload at that moment holds the inputs
        # in exactly that order (pew-nav run --record; replays reproduce it).
        self.arrival_order: Callable[[Any], int] = _no_order
        self.last_order = 0

    # Called from zenoh's threads (or a test) ---------------------------------------------
    def offer_bytes(self, payload: bytes | bytearray | memoryview, source: str = "") -> None:
        """A payload as it came off the wire; ``source`` names its publisher (``""``: unknown)."""
        trace = self.trace
        if trace is not None:
            trace.begin()
        now = self._clock.now()
        if self._max_bytes is not None and len(payload) > self._max_bytes:
            size = f"{len(payload)} bytes, at most {self._max_bytes} for {self.kind.__name__}"
            self._store(None, now, [f"undecodable: too large: {size}"], payload)
            return
        try:
            value = decode(self.kind, payload)
        except DecodeError as exc:
            self._store(None, now, [f"undecodable: {exc}"], payload)
            return
        if trace is not None:
            trace.mark(DECODED)
        self._offer(value, now, payload, source)

    def offer(self, value: M, source: str = "") -> None:
        """An already decoded message (in-process feeds, tests) from publisher ``source``."""
        self._offer(value, self._clock.now(), source=source)

    def _offer(self, value: M, now: float, payload: Any = None, source: str = "") -> None:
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
        self._store(value, now, problems, payload, source)

    def _store(
        self,
        value: M | None,
        now: float,
        problems: list[str],
        payload: Any = None,
        source: str = "",
    ) -> None:
        with self._cond:
            self._arrivals += 1
            self._last_arrival = now
            self.last_order = arrival = self.arrival_order(payload)
            if value is None:
                self.decode_errors += 1
                self.last_problem = problems[0]
            else:
                self._last_decoded = value
                if not problems and (order := self._time_line(value, now, source, arrival)):
                    problems = [order]
                if problems:
                    self.invalid += 1
                    self.last_problem = "; ".join(problems)
                else:
                    self.valid += 1
                    self._latest = Sample(value, now, self.valid, arrival)
                    if payload is not None:
                        self.last_payload = payload
            self._cond.notify_all()
        if self.trace is not None:
            self.trace.mark(STORED)
        hook = self.on_arrival
        # Only a valid sample may start (claim) a tick: junk at any rate must not pace the LL.
        if hook is not None and not problems and value is not None:
            hook(now)

    def _time_line(self, value: M, now: float, source: str, arrival: int) -> str:
        """Check ``value`` against the time line and its publisher's order ('' if it is
        accepted, which records it); the caller holds the lock."""
        window = self._reorder_window_s
        stamp = getattr(value, "stamp", None)
        if window is None or stamp is None:
            return ""
        offset, line = stamp - now, self._line
        if line is None:
            self._line = _TimeLine(offset, source, now)
            self._accept(source, stamp, now)
            return ""
        line_quiet = now - line.last > window
        off = self._stamp_window_s is not None and abs(offset - line.offset) > self._stamp_window_s
        if off and not line_quiet:
            self.off_time_line += 1
            return (
                f"off its time line: stamp {stamp:.9g} s is {offset - line.offset:+.6g} s from "
                f"this topic's line (inputs.stamp_window_s = {self._stamp_window_s:g} s)"
            )
        newest = self._sources.get(source)
        back = newest is not None and stamp <= newest[0]
        if back and not (line_quiet or now - newest[1] > window):
            self.out_of_order += 1
            what = "duplicate" if stamp == newest[0] else "out of order"
            return f"{what}: stamp {stamp:.9g} s, newest valid of its source {newest[0]:.9g} s"
        if line_quiet and (off or back or source != line.source):
            # The line's publisher went quiet and this one is not its continuation: a restart.
            self._sources.clear()
            self.time_lines += 1
            self.line_start_order = arrival
            line.source = source
        elif back:
            self._sources.pop(source, None)  # a quiet non-owner restarted: only its own order
        if line_quiet:
            line.source = source
        if source == line.source:
            line.offset, line.last = offset, now  # follows the publisher's drift
        self._accept(source, stamp, now)
        return ""

    def _accept(self, source: str, stamp: float, now: float) -> None:
        sources = self._sources
        sources[source] = (stamp, now)
        sources.move_to_end(source)
        while len(sources) > MAX_SOURCES:
            sources.popitem(last=False)

    def restart_time_line(self) -> None:
        """Forget the time line and every publisher's order: the next sample starts a new line
        (lockstep, when the simulator's clock went back)."""
        with self._cond:
            self._line = None
            self._sources.clear()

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

    def wait_valid_count(self, after: int, until: float) -> bool:
        """Wait until more than ``after`` valid samples have arrived (or ``until``)."""
        return self._clock.wait_for(self._cond, lambda: self.valid > after, until)

    @property
    def valid_trigger(self) -> ValidArrivals:
        """This stream's valid samples as a loop trigger (alignment, ``MidpointPhase``): bad ones,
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
            "off_time_line": self.off_time_line,  # included in invalid
            "time_lines": self.time_lines,  # new time lines after the first
        }


class ValidArrivals:
    """A :class:`~pew_runtime.node.loops.Trigger` over a stream's valid samples only."""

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
        if self._stream.wait_valid_count(after, until):
            return self.last_arrival
        return None


def _goal_validator(odom_frame: str, any_frame: bool) -> Callable[[GoalPose], list[str]]:
    """``any_frame`` (TF on): a goal in another frame is taken once TF links it to the odometry
    frame (``GoalIntake.poll``); without TF it is refused here."""
    frame = None if any_frame else odom_frame
    return lambda goal: validate_goal(goal, frame)


@dataclass
class Inputs:
    """The runtime's input streams; ``zenoh_runtime.subscribe_inputs`` binds them to zenoh keys."""

    scan: Stream[Scan]
    image: Stream[Image] | Stream[CompressedImage]  # sensors.image_transport
    odom: Stream[Odometry]
    goal: Stream[GoalPose]
    clock: Stream[Clock]
    # Undeclare the transport's subscriptions (zenoh_runtime.subscribe_inputs), run by close().
    _subscribers: list[Callable[[], None]] = field(default_factory=list)
    # Converts and resizes images for the PEW model (None: images must be the spec's already).
    image_adapter: ImageAdapter | None = None
    tf: TfBuffer | None = None  # tf + tf_static (None: tf.enabled = false)
    camera: bool = True  # sensors.camera: false, the image stream is never subscribed

    @classmethod
    def create(cls, spec: Spec, config: RuntimeConfig, clock: TimeSource) -> Inputs:
        # Sensor streams refuse reordered and duplicated stamps within their watchdog timeout
        # (see Stream). Goals may legitimately repeat or carry an older stamp (a new position),
        # and the clock is only read in lockstep, where the bridge never reorders.
        wd, sensors = config.watchdog, config.sensors
        tf = TfBuffer(config.tf.buffer_s) if config.tf.enabled else None
        mount_of = None
        if tf is not None and sensors.mount == "tf":
            base = config.tf.base_frame

            def mount_of(frame: str) -> Mount | None:
                if frame.lstrip("/") in ("", base.lstrip("/")):
                    return Mount()  # a scan in the robot's own frame needs no mount
                pose = tf.static_pose(base, frame)
                return None if pose is None else Mount(pose.x, pose.y, pose.yaw)

        # Other lidar layouts are resampled in the callback (cheap); images are converted (and
        # compressed ones decoded) on the camera's thread (pew_runtime.node.camera: far costlier
        # at camera resolutions, so never in a callback or a tick; docs/results.md, "Sensor
        # adaptation"), so the callback only refuses the images that cannot be adapted. The
        # lidar's mount comes from the config or else from tf_static (base_link -> the scan's
        # frame).
        # The adapter also brings every scan's readings to REP 117's terms (0.0 from an LDS is
        # no return); ``sensors.adapt = false`` only stops it resampling other layouts.
        scan_adapter = ScanAdapter(
            spec.lidar, sensors.lidar_mount(), mount_of, resample=sensors.adapt
        )
        image_adapter = ImageAdapter(spec.camera) if sensors.adapt else None
        image_check = image_adapter.problems if image_adapter else lambda m: validate_image(m, spec)
        # In real time every sensor stamp must follow its topic's time line within
        # inputs.stamp_window_s of the runtime's clock; in lockstep stamps are the simulator's
        # time, which runs at any pace against ours, so only the order is kept.
        window = None if config.sim.enabled else config.inputs.stamp_window_s
        return cls(
            scan=Stream(
                "scan",
                Scan,
                clock,
                lambda m: validate_scan(m, spec),
                wd.scan_timeout_s,
                adapt=scan_adapter,
                stamp_window_s=window,
            ),
            image=(
                Stream(
                    "image", Image, clock, image_check, wd.image_timeout_s, stamp_window_s=window
                )
                if sensors.image_transport == "raw"
                else Stream(  # decoded on the camera's thread (pew_runtime.node.camera)
                    "image",
                    CompressedImage,
                    clock,
                    compressed_check(sensors.image_max_pixels),
                    wd.image_timeout_s,
                    stamp_window_s=window,
                )
            ),
            odom=Stream(
                "odom",
                Odometry,
                clock,
                lambda m: validate_odometry(m, spec),
                wd.odom_timeout_s,
                stamp_window_s=window,
                max_bytes=SMALL_MESSAGE_BYTES,
            ),
            goal=Stream(
                "goal",
                GoalPose,
                clock,
                _goal_validator(config.navigation.odom_frame, tf is not None),
                max_bytes=SMALL_MESSAGE_BYTES,
            ),
            clock=Stream("clock", Clock, clock, max_bytes=CLOCK_MESSAGE_BYTES),
            image_adapter=image_adapter,
            tf=tf,
            camera=sensors.camera,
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

    def restart_time_lines(self) -> None:
        """Every stream starts a new time line with its next sample."""
        for stream in self.streams().values():
            stream.restart_time_line()

    def set_tap(self, tap: Callable[[str, bytes | bytearray | memoryview], None]) -> None:
        """Hand every input payload, as it arrives, to ``tap(topic, payload)`` (topic: scan,
        image, odom, goal, clock, tf, tf_static): a recording in the runtime's own order."""
        self._tap = tap

    def add_closer(self, close: Callable[[], None]) -> None:
        """Run ``close`` on :meth:`close` (a transport's subscriber undeclaring itself)."""
        self._subscribers.append(close)

    def close(self) -> None:
        for close in self._subscribers:
            close()
        self._subscribers.clear()

"""Fixed-rate loops on absolute deadlines, with overrun and jitter statistics (LeRobot-style).

A loop that sleeps ``period`` after its work drifts by the work time every tick; these loops
schedule tick ``k`` at ``t0 + k * period`` instead, so the rate holds whatever the work costs,
and a tick whose work runs past the next deadline is counted as an overrun and the deadlines it
missed are skipped (never bunched up to "catch up", which would send a burst of commands).

The time source is injectable (:class:`TimeSource`): :class:`MonotonicClock` on the robot,
:class:`FakeClock` in tests, a discrete-event clock that runs scheduled callbacks (a sensor
sample arriving, say) as time advances, so loop timing is tested exactly and instantly.

Phase alignment (:class:`Alignment`): the LL loop keeps its fixed period but starts each tick
just after a scan arrives, instead of acting on data up to one period old. The tick's window
opens ``early_s`` before its deadline and closes ``slack_s`` after it; a scan arriving in that
window starts the tick at once and re-phases the following deadlines towards that arrival. A
stream that runs ahead of the grid (its scan came before the window opened) moves the next
window onto its predicted next arrival, the nearer way round. Every re-phasing is a correction
of the fixed grid, and the corrections within any :data:`RATE_WINDOW_S` are held to a phase
budget (:meth:`RateLoop._budgeted`), so no pattern of arrivals can change the loop's rate by
more than one tick per window (junk or floods on ``scan`` would otherwise pull it to 13 Hz:
docs/results.md, "The LL rate under floods and odd lidars"). When the stream stops, the loop
carries on at its own rate, ticking at deadline + slack (the watchdog decides what to command).

Claims (:meth:`RateLoop.enable_claims`): waking the loop's thread when a scan arrives costs a
thread hand-over (a wake-up, the GIL, the scheduler), which on a busy machine is most of the
runtime's jitter (docs/results.md, "Ticking in the scan's callback thread"). With claims on, the
thread that delivered the event (zenoh's callback thread) calls :meth:`RateLoop.claim` and, when
the window is open, runs the tick itself at once; the loop's own thread only ticks when no event
came by deadline + slack. Both ticks go through the same window under one lock, so they never
run at the same time and the timing statistics mean the same thing either way.

Pre-warm (:meth:`RateLoop.enable_prewarm`, claims only): on a CPU that idles between ticks
the tick's code and data leave the caches within milliseconds: an LL network call after one
control period of sleep costs many times what it costs back to back, and a warm-up call a few
milliseconds earlier wins back only part of that (``benchmarks/bench_cold_tick.py``;
docs/results.md, "The cold LL tick"). So the loop's thread runs a dry tick ``lead_s`` before
the predicted event, then busy-yields (GIL released) up to ``spin_s`` until the claim, repeating
the dry tick every ``rewarm_s``, so the claim finds its caches warm. Cost: up to ``spin_s`` of
one core per period.
"""

from __future__ import annotations

import heapq
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# Releases the GIL and lets any runnable thread have the core (time.sleep(0) where the OS has
# no sched_yield).
_yield_cpu: Callable[[], None] = getattr(os, "sched_yield", None) or (lambda: time.sleep(0))

# ----------------------------------------------------------------------------------------------
# Clocks
# ----------------------------------------------------------------------------------------------


class TimeSource(Protocol):
    """Seconds on a monotonic time line, and the two ways a loop waits on it (``MonotonicClock``,
    ``FakeClock``; not the ``rosgraph_msgs/Clock`` message, ``pew_runtime.wire.Clock``)."""

    def now(self) -> float: ...

    def sleep_until(self, t: float, interrupt: threading.Event | None = None) -> bool:
        """Return once ``now() >= t``, or early (True) when ``interrupt`` is set."""
        ...

    def wait_for(
        self, cond: threading.Condition, predicate: Callable[[], bool], until: float
    ) -> bool:
        """Wait on ``cond`` until ``predicate()`` holds (True) or the clock reaches ``until``."""
        ...


class MonotonicClock:
    """``time.monotonic`` (CLOCK_MONOTONIC, shared by every process on Linux)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float, interrupt: threading.Event | None = None) -> bool:
        # Loop: Event.wait/time.sleep may return a little early; the deadline is absolute.
        while True:
            remaining = t - time.monotonic()
            if remaining <= 0:
                return False
            if interrupt is None:
                time.sleep(remaining)
            elif interrupt.wait(remaining):
                return True

    def wait_for(
        self, cond: threading.Condition, predicate: Callable[[], bool], until: float
    ) -> bool:
        with cond:
            return cond.wait_for(predicate, max(0.0, until - time.monotonic()))


class FakeClock:
    """A discrete-event clock for tests: time moves only when a loop waits or ``advance`` runs.

    ``call_at(t, fn)`` schedules ``fn()`` at time ``t``; waiting runs due callbacks in time
    order (setting ``now()`` to each one's time first), so "a scan arrives at 0.31 s" is a
    callback and a loop waiting for it wakes at exactly 0.31 s. ``oversleep_s`` makes every
    ``sleep_until`` wake that much late, to test jitter statistics. Single-threaded only.
    """

    def __init__(self, start: float = 0.0, oversleep_s: float | Callable[[], float] = 0.0) -> None:
        self._t = float(start)
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = 0
        self._oversleep = oversleep_s if callable(oversleep_s) else (lambda: float(oversleep_s))

    def now(self) -> float:
        return self._t

    def call_at(self, t: float, fn: Callable[[], None]) -> None:
        heapq.heappush(self._events, (float(t), self._seq, fn))
        self._seq += 1

    def _run_until(self, t: float, predicate: Callable[[], bool] | None = None) -> bool:
        while self._events and self._events[0][0] <= t:
            when, _, fn = heapq.heappop(self._events)
            self._t = max(self._t, when)
            fn()
            if predicate is not None and predicate():
                return True
        self._t = max(self._t, t)
        return False

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass (work taking time), running the callbacks due meanwhile."""
        self._run_until(self._t + dt)

    def sleep_until(self, t: float, interrupt: threading.Event | None = None) -> bool:
        if interrupt is not None and interrupt.is_set():
            return True
        self._run_until(max(t, self._t) + self._oversleep())
        return interrupt is not None and interrupt.is_set()

    def wait_for(
        self, cond: threading.Condition, predicate: Callable[[], bool], until: float
    ) -> bool:
        # No lock: single-threaded, and the callbacks take ``cond`` themselves.
        if predicate():
            return True
        return self._run_until(until, predicate) or predicate()


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


class RollingStats:
    """The last ``window`` samples of one quantity, for percentiles in diagnostics.

    Writes are one float store (atomic under the GIL), so a loop records without a lock and a
    diagnostics thread may read at any time (at worst it sees one sample early or late).
    """

    def __init__(self, window: int = 1000) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._buf = np.zeros(window, dtype=np.float64)
        self._n = 0  # samples ever recorded

    def add(self, value: float) -> None:
        self._buf[self._n % len(self._buf)] = value
        self._n += 1

    @property
    def count(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        """The samples in the window (not in time order once it has wrapped)."""
        return self._buf[: min(self._n, len(self._buf))].copy()

    def percentile(self, q: float) -> float:
        v = self.values()
        return float(np.percentile(v, q)) if len(v) else math.nan

    def max(self) -> float:
        v = self.values()
        return float(v.max()) if len(v) else math.nan


@dataclass(frozen=True)
class LoopStats:
    """A snapshot of one loop's timing. Jitter = how late a tick started after it was due."""

    name: str
    period_s: float
    ticks: int
    overruns: int  # ticks whose work ended past the next deadline
    missed: int  # deadlines skipped because of overruns
    aligned: int  # ticks started by a trigger (phase alignment)
    rate_hz: float  # achieved, over the stats window
    jitter_p50_s: float
    jitter_p99_s: float
    jitter_max_s: float
    work_p50_s: float
    work_p99_s: float
    rate_recent_hz: float = math.nan  # achieved over the last RATE_WINDOW_S (5 s)


# The window the LL's rate is held over (within 2 % of the spec's over any 5 s) and
# diagnostics measure ``rate_recent_hz`` over.
RATE_WINDOW_S = 5.0


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------


class Trigger(Protocol):
    """An event stream a loop can align its phase to (a sensor topic)."""

    @property
    def arrivals(self) -> int:
        """Events so far (monotonic count)."""
        ...

    @property
    def last_arrival(self) -> float:
        """Arrival time of the newest event (clock seconds)."""
        ...

    def wait_arrival(self, after: int, until: float) -> float | None:
        """Wait until more than ``after`` events have arrived or the clock reaches ``until``;
        returns the newest event's arrival time, or None on timeout."""
        ...


@dataclass(frozen=True)
class Alignment:
    trigger: Trigger
    early_s: float  # how long before its deadline an event may start a tick
    slack_s: float  # how long past its deadline a tick waits for a late event

    def __post_init__(self) -> None:
        if self.early_s < 0 or self.slack_s < 0:
            raise ValueError("alignment early_s and slack_s must be >= 0")


@dataclass(frozen=True)
class MidpointPhase:
    """Keep an unaligned loop's ticks midway between the events of a stream.

    The PEW, HL, watchdog and diagnostics loops run on their own grids; where one lands on the
    scans' arrival, its Python work (and its hold on the GIL) delays every scan it meets, for the
    whole run, since both grids keep their phase. Measured: runs whose PEW ticks met every other
    scan had those scans reach the callback milliseconds after the others (docs/results.md, "The
    other loops' phase").
    With this, each next deadline moves at most ``max_step_s`` towards the midpoint between the
    stream's events, so the loop keeps its own rate; without fresh events (none for two of the
    stream's periods) the grid stays put.
    """

    trigger: Trigger
    period_s: float  # the stream's nominal period
    max_step_s: float = 0.005

    def __post_init__(self) -> None:
        if not self.period_s > 0 or not 0 < self.max_step_s < self.period_s / 2:
            raise ValueError("between: period_s > 0 and max_step_s in (0, period_s / 2)")

    def shift(self, deadline: float, now: float) -> float:
        """How far to move ``deadline`` (s) towards the next midpoint between events."""
        last = self.trigger.last_arrival
        if not math.isfinite(last) or now - last > 2 * self.period_s:
            return 0.0
        error = self.period_s / 2 - (deadline - last) % self.period_s  # in (-T/2, T/2]
        return min(max(error, -self.max_step_s), self.max_step_s)


@dataclass(frozen=True)
class Tick:
    index: int
    deadline: float  # the scheduled time on the loop's grid
    due: float  # when the tick should have started (an aligned tick: its event's arrival)
    start: float  # when it did start
    aligned: bool  # started by a trigger event
    anchor: float | None = None  # the event the next deadlines are phased to, if any

    @property
    def lateness(self) -> float:
        return self.start - self.due


class RateLoop:
    """Tick at a fixed period on absolute deadlines; ``run(step)`` or ``wait()``/``finish()``.

    ``wait`` blocks until the next tick is due and returns it (None once stopped); ``finish``
    records the work time and schedules the next deadline. A stopped loop wakes at once.
    """

    def __init__(
        self,
        name: str,
        period_s: float,
        clock: TimeSource,
        *,
        alignment: Alignment | None = None,
        between: MidpointPhase | None = None,
        window: int = 1000,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"{name}: period must be > 0, got {period_s}")
        if alignment is not None and between is not None:
            raise ValueError(f"{name}: a loop is aligned to events or kept between them, not both")
        self.between = between
        if alignment is not None and alignment.early_s >= period_s:
            raise ValueError(f"{name}: alignment early_s must be below the period")
        self.name, self.period_s, self.clock, self.alignment = name, period_s, clock, alignment
        self._stop = threading.Event()
        self._next: float | None = None
        self._consumed = 0  # trigger events seen by the previous tick
        self._index = 0
        self.ticks = self.overruns = self.missed = self.aligned_ticks = 0
        self.jitter = RollingStats(window)
        self.work = RollingStats(window)
        self._starts = RollingStats(window)
        self._recent: deque[float] = deque()  # tick starts of the last RATE_WINDOW_S
        # Phase budget of an aligned loop: the grid's corrections (re-phasing to events) sum, over
        # any RATE_WINDOW_S, to at most this in either direction (see _budgeted).
        self._budget_s = 0.0
        if alignment is not None:
            self._budget_s = max(0.0, 0.95 * period_s - alignment.early_s - alignment.slack_s)
        self._prefix: deque[tuple[float, float]] = deque([(-math.inf, 0.0)])
        # Claims: the window state is shared by the loop's thread and the trigger's thread.
        self._claims = False
        self._cond = threading.Condition(threading.Lock())
        self._window_open = False
        self._claimed: Tick | None = None
        self._claim_done = False
        # Pre-warm (claims only): a call run this long before each predicted event.
        self._prewarm: Callable[[], bool] | None = None
        self._prewarm_lead_s = 0.0
        self._spin_s = self._rewarm_s = 0.0
        self.prewarms = 0

    # ------------------------------------------------------------------------------ control
    def start(self, at: float | None = None) -> None:
        """Put the first deadline at ``at`` (default: now). Implicit on the first ``wait``."""
        self._next = self.clock.now() if at is None else float(at)

    def stop(self) -> None:
        self._stop.set()
        with self._cond:  # wake a loop thread waiting for a claim
            self._window_open = False
            self._cond.notify_all()

    def enable_claims(self) -> None:
        """Let the trigger's thread run aligned ticks itself (:meth:`claim`); real clocks only
        (a :class:`FakeClock` test drives ``wait``/``finish`` from one thread)."""
        if self.alignment is None:
            raise ValueError(f"{self.name}: claims need an aligned loop")
        self._claims = True

    def enable_prewarm(
        self, fn: Callable[[], bool], lead_s: float, spin_s: float = 0.0, rewarm_s: float = 0.0
    ) -> None:
        """Run ``fn`` in the loop's thread ``lead_s`` before each deadline (the predicted
        event, once the loop is phase-aligned) unless the tick was claimed already, then
        busy-yield up to ``spin_s`` or until the claim, running ``fn`` again every
        ``rewarm_s`` (0: once); claims only. ``fn`` returns whether the next tick has work
        worth keeping warm (False: no spinning this period, e.g. no goal); it must not raise,
        and it runs outside the loop's lock, so a claim arriving meanwhile runs at once."""
        if not self._claims:
            raise ValueError(f"{self.name}: pre-warm needs claims")
        assert self.alignment is not None
        if not 0 < lead_s <= self.alignment.early_s:
            raise ValueError(f"{self.name}: pre-warm lead must be in (0, align early_s]")
        if not 0 <= spin_s < self.period_s:
            raise ValueError(f"{self.name}: pre-warm spin must be in [0, period)")
        if rewarm_s < 0:
            raise ValueError(f"{self.name}: re-warm interval must be >= 0")
        self._prewarm, self._prewarm_lead_s, self._spin_s = fn, lead_s, spin_s
        self._rewarm_s = rewarm_s

    def claim(self, arrival: float) -> Tick | None:
        """Called by the trigger's thread on each event: the tick to run now (then
        :meth:`finish` it), or None when the window is not open (the loop's thread handles
        the event at its next tick, as without claims)."""
        with self._cond:
            if not self._claims or not self._window_open or self._claimed is not None:
                return None
            if self.stopped or self._next is None:
                return None
            assert self.alignment is not None
            self._consumed = self.alignment.trigger.arrivals
            tick = self._tick(self._next, arrival, aligned=True, anchor=arrival)
            self._claimed, self._claim_done = tick, False
            return tick

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    # -------------------------------------------------------------------------------- ticks
    def wait(self) -> Tick | None:
        if self._next is None:
            self.start()
        assert self._next is not None
        deadline = self._next
        if self.alignment is None:
            if self.clock.sleep_until(deadline, self._stop) or self.stopped:
                return None
            return self._tick(deadline, deadline, aligned=False)
        align = self.alignment
        if self._claims:
            return self._wait_claimable()
        if self.clock.sleep_until(deadline - align.early_s, self._stop) or self.stopped:
            return None
        seen = align.trigger.arrivals
        # An event that came after the previous tick but before this window opened: the
        # stream runs ahead of the grid. Only an event inside the window starts a tick early.
        pending = align.trigger.last_arrival if seen > self._consumed else None
        until = deadline + align.slack_s
        arrival = align.trigger.wait_arrival(seen, until)
        if self.stopped:
            return None
        self._consumed = align.trigger.arrivals
        if arrival is not None:
            return self._tick(deadline, arrival, aligned=True, anchor=arrival)
        return self._tick(deadline, until, aligned=False, anchor=pending)

    def _wait_claimable(self) -> Tick | None:
        """``wait`` with claims on: open the window, let the trigger's thread claim the tick;
        return a tick only when none was claimed by deadline + slack."""
        align = self.alignment
        assert align is not None
        while True:
            assert self._next is not None
            deadline = self._next
            if self.clock.sleep_until(deadline - align.early_s, self._stop) or self.stopped:
                return None
            with self._cond:
                self._window_open, self._claimed = True, None
            seen = align.trigger.arrivals
            # As without claims: an event before the window opened means the stream leads.
            pending = align.trigger.last_arrival if seen > self._consumed else None
            until = deadline + align.slack_s
            if self._prewarm is not None:
                self._run_prewarm(deadline - self._prewarm_lead_s)
            with self._cond:
                while not self.stopped and not (self._claimed is not None and self._claim_done):
                    if self._claimed is None and self.clock.now() >= until:
                        break
                    # A claimed tick is being run: wait for its finish, however long it takes.
                    timeout = None if self._claimed is not None else until - self.clock.now()
                    self._cond.wait(timeout)
                self._window_open = False  # from here on a claim returns None
                claimed, self._claimed = self._claimed, None
            if self.stopped:
                return None
            if claimed is not None:
                continue  # the trigger's thread ran the tick; finish() set the next deadline
            self._consumed = align.trigger.arrivals
            return self._tick(deadline, until, aligned=False, anchor=pending)

    def _run_prewarm(self, at: float) -> None:
        """Wait (window open, claims allowed) until ``at``, pre-warm unless the tick was
        claimed meanwhile, then keep this core busy until a claim or ``spin_s`` ran out."""
        assert self._prewarm is not None
        with self._cond:
            while not self.stopped and self._claimed is None and self.clock.now() < at:
                self._cond.wait(at - self.clock.now())
            if self.stopped or self._claimed is not None:
                return
        self.prewarms += 1
        if not self._prewarm():
            return  # nothing for the next tick to do: do not burn the core waiting
        last = self.clock.now()
        until = last + self._spin_s
        # sched_yield releases the GIL (the claim needs it) and hands the core to any thread
        # woken on it; an idle core would instead halt and, on a VM, be given to another guest.
        # Caches decay even on a busy core (an SMT sibling is someone else's), so the dry tick
        # is repeated every ``rewarm_s`` while waiting.
        while self._claimed is None and not self.stopped and (now := self.clock.now()) < until:
            if self._rewarm_s > 0 and now - last >= self._rewarm_s:
                self.prewarms += 1
                if not self._prewarm():
                    return
                last = self.clock.now()
            else:
                _yield_cpu()

    def _tick(
        self, deadline: float, due: float, *, aligned: bool, anchor: float | None = None
    ) -> Tick:
        start = self.clock.now()
        tick = Tick(self._index, deadline, due, start, aligned, anchor)
        self._index += 1
        self.jitter.add(max(0.0, start - due))
        self._starts.add(start)
        recent = self._recent
        recent.append(start)
        while len(recent) > 2 and recent[1] <= start - RATE_WINDOW_S:
            recent.popleft()
        return tick

    def finish(self, tick: Tick) -> None:
        """Record the tick's work and schedule the next deadline (skipping any it overran)."""
        end = self.clock.now()
        self.ticks += 1
        self.aligned_ticks += tick.aligned
        self.work.add(end - tick.start)
        nxt = self._next_deadline(tick)
        if end > nxt:
            self.overruns += 1
            skipped = math.floor((end - nxt) / self.period_s) + 1
            self.missed += skipped
            nxt += skipped * self.period_s
        with self._cond:
            self._next = nxt
            if tick is self._claimed:
                self._claim_done = True
                self._cond.notify_all()

    def _next_deadline(self, tick: Tick) -> float:
        period = self.period_s
        if tick.anchor is None:
            nxt = tick.deadline + period  # no events: the grid stays put
            if self.alignment is not None:
                return self._budgeted(tick, nxt)
            return nxt if self.between is None else nxt + self.between.shift(nxt, tick.start)
        if tick.aligned:
            # Re-phase the grid to the event that started the tick (within the budget).
            return self._budgeted(tick, tick.anchor + period)
        # The stream leads the grid (its event came before the window opened): move the next
        # window onto the event's predicted arrival, the nearer way round (within the budget).
        grid = tick.deadline + period
        shift = (tick.anchor + period - grid + period / 2) % period - period / 2
        return self._budgeted(tick, grid + shift)

    def _budgeted(self, tick: Tick, wanted: float) -> float:
        """The next deadline of an aligned loop: ``wanted``, with its phase correction (the
        shift from the fixed grid, ``tick.deadline + period``) clamped so that the corrections
        of any run of ticks within :data:`RATE_WINDOW_S` sum to at most ``_budget_s`` either way.

        Why: were every aligned tick to re-phase the grid to its event, events early in each
        window (junk at 100 Hz, a 10 kHz flood) would pull the LL to 13 Hz, and late ones would
        drag it down. With the budget, the starts of the ticks in any window W lie on a grid whose
        span differs from (n - 1) periods by at most the budget, and each start lies within
        [deadline - early, deadline + slack]; budget + early + slack < period then gives
        W / period +- 1 ticks in any window (10 Hz over 5 s: 49-51, within 2 %), whatever
        arrives. Lock-on to a new stream phase (up to the budget, 50 ms by default) is still
        immediate; a steady stream costs nothing (its corrections sum to its jitter)."""
        period = self.period_s
        grid = tick.deadline + period
        prefix = self._prefix
        while len(prefix) > 2 and prefix[1][0] < tick.start - RATE_WINDOW_S - period:
            prefix.popleft()
        last = prefix[-1][1]
        sums = [p for _, p in prefix]
        budget = self._budget_s
        lo, hi = max(sums) - budget - last, min(sums) + budget - last
        assert self.alignment is not None
        # Never open the next window before this tick started (the tick would follow at once).
        floor = tick.start + self.alignment.early_s - grid
        correction = min(max(wanted - grid, lo, floor), max(hi, floor))
        prefix.append((tick.start, last + correction))
        return grid + correction

    def run(self, step: Callable[[Tick], None]) -> None:
        """Call ``step(tick)`` every period until ``stop()``; an exception ends the loop."""
        while (tick := self.wait()) is not None:
            try:
                step(tick)
            finally:
                self.finish(tick)

    # -------------------------------------------------------------------------------- stats
    def achieved_rate_hz(self) -> float:
        starts = self._starts.values()
        if len(starts) < 2:
            return math.nan
        span = float(starts.max() - starts.min())
        return (len(starts) - 1) / span if span > 0 else math.nan

    def recent_rate_hz(self) -> float:
        """Ticks per second over the last :data:`RATE_WINDOW_S` before the newest tick (over
        what there is, while the loop has run for less)."""
        recent = list(self._recent)
        if len(recent) < 2:
            return math.nan
        newest = recent[-1]
        if recent[0] <= newest - RATE_WINDOW_S:  # a full window: count what lies inside it
            return sum(1 for t in recent if t > newest - RATE_WINDOW_S) / RATE_WINDOW_S
        span = newest - recent[0]
        return (len(recent) - 1) / span if span > 0 else math.nan

    def stats(self) -> LoopStats:
        return LoopStats(
            name=self.name,
            period_s=self.period_s,
            ticks=self.ticks,
            overruns=self.overruns,
            missed=self.missed,
            aligned=self.aligned_ticks,
            rate_hz=self.achieved_rate_hz(),
            jitter_p50_s=self.jitter.percentile(50),
            jitter_p99_s=self.jitter.percentile(99),
            jitter_max_s=self.jitter.max(),
            work_p50_s=self.work.percentile(50),
            work_p99_s=self.work.percentile(99),
            rate_recent_hz=self.recent_rate_hz(),
        )

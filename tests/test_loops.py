"""Fixed-rate loops under a fake clock: absolute deadlines, overruns, jitter, phase alignment."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from helpers import wait_until

from pew_runtime.node.lockstep import SimSchedule
from pew_runtime.node.loops import (
    Alignment,
    FakeClock,
    MidpointPhase,
    MonotonicClock,
    RateLoop,
    RollingStats,
)

pytestmark = pytest.mark.timeout(30)


class Events:
    """A Trigger fed by the fake clock: each scheduled time is one arrival."""

    def __init__(self, clock: FakeClock, times: list[float]) -> None:
        self.clock = clock
        self.cond = threading.Condition()
        self._arrivals = 0
        self.last = float("nan")
        for t in times:
            clock.call_at(t, self._arrive)

    def _arrive(self) -> None:
        self._arrivals += 1
        self.last = self.clock.now()

    @property
    def arrivals(self) -> int:
        return self._arrivals

    @property
    def last_arrival(self) -> float:
        return self.last

    def wait_arrival(self, after: int, until: float) -> float | None:
        ok = self.clock.wait_for(self.cond, lambda: self._arrivals > after, until)
        return self.last if ok else None


def run_ticks(loop: RateLoop, n: int, work=lambda tick: None) -> list:
    ticks = []
    for _ in range(n):
        tick = loop.wait()
        assert tick is not None
        work(tick)
        loop.finish(tick)
        ticks.append(tick)
    return ticks


def test_deadlines_are_absolute_so_work_never_drifts_the_rate() -> None:
    clock = FakeClock(start=5.0)
    loop = RateLoop("t", 0.1, clock)
    # Work of 60 % of the period every tick: a sleep(period)-after-work loop would run at
    # 6.25 Hz; deadlines on the grid keep 10 Hz exactly.
    ticks = run_ticks(loop, 10_000, lambda tick: clock.advance(0.06))
    starts = np.array([t.start for t in ticks])
    np.testing.assert_allclose(starts, 5.0 + 0.1 * np.arange(10_000), atol=1e-9)
    assert loop.overruns == 0 and loop.missed == 0
    assert loop.stats().rate_hz == pytest.approx(10.0, rel=1e-6)
    assert loop.stats().jitter_p99_s == pytest.approx(0.0, abs=1e-9)
    assert loop.stats().work_p50_s == pytest.approx(0.06)


def test_overrun_is_counted_and_missed_deadlines_skipped_not_bunched() -> None:
    clock = FakeClock()
    loop = RateLoop("t", 0.1, clock)
    durations = iter([0.01, 0.25, 0.01, 0.01, 0.12, 0.01])
    ticks = run_ticks(loop, 6, lambda tick: clock.advance(next(durations)))
    starts = [round(t.start, 9) for t in ticks]
    # 0.25 s of work from 0.1 overruns 0.2 and 0.3: the next tick is at 0.4 (not 0.2 and 0.3
    # back to back); 0.12 s of work from 0.6 overruns 0.7: next at 0.8.
    assert starts == [0.0, 0.1, 0.4, 0.5, 0.6, 0.8]
    assert loop.overruns == 2 and loop.missed == 3
    assert all(t.lateness == pytest.approx(0.0, abs=1e-9) for t in ticks)


def test_jitter_statistics_measure_late_wakes() -> None:
    lateness = iter([0.0005] * 98 + [0.004, 0.004] + [0.0] * 10)
    clock = FakeClock(oversleep_s=lambda: next(lateness))
    loop = RateLoop("t", 0.1, clock)
    loop.start(at=0.0)
    run_ticks(loop, 100)
    stats = loop.stats()
    assert stats.jitter_p50_s == pytest.approx(0.0005)
    assert stats.jitter_p99_s == pytest.approx(0.004)
    assert stats.jitter_max_s == pytest.approx(0.004)
    assert stats.overruns == 0
    # Late wakes do not shift the grid: the last tick is due at 9.9 s.
    assert loop.wait().deadline == pytest.approx(10.0)  # type: ignore[union-attr]


def test_phase_aligns_to_the_event_stream() -> None:
    clock = FakeClock()
    # Events at 10 Hz, phase 0.037 s, with +-4 ms of jitter.
    rng = np.random.default_rng(0)
    times = 0.037 + 0.1 * np.arange(50) + rng.uniform(-0.004, 0.004, 50)
    events = Events(clock, list(times))
    loop = RateLoop("ll", 0.1, clock, alignment=Alignment(events, early_s=0.025, slack_s=0.02))
    loop.start(at=0.0)
    ticks = run_ticks(loop, 50)
    # The grid starts 37 ms behind the stream. Tick 0 (nothing yet) and tick 1 (the event came
    # before its window) fire at deadline + slack; tick 1 re-phases the grid to the stream, and
    # from tick 2 on every tick starts the moment its event arrives.
    assert [t.aligned for t in ticks[:3]] == [False, False, True]
    assert ticks[1].start - ticks[0].start >= 0.1 and ticks[2].start - ticks[1].start >= 0.05
    starts = np.array([t.start for t in ticks[2:]])
    np.testing.assert_allclose(starts, times[2:50], atol=1e-9)
    assert loop.stats().jitter_p99_s == pytest.approx(0.0, abs=1e-9)


def test_alignment_keeps_the_rate_when_the_stream_stops_or_is_faster() -> None:
    clock = FakeClock()
    # 20 Hz events for 1 s, then silence.
    events = Events(clock, list(0.01 + 0.05 * np.arange(20)))
    loop = RateLoop("ll", 0.1, clock, alignment=Alignment(events, early_s=0.025, slack_s=0.02))
    loop.start(at=0.0)
    ticks = run_ticks(loop, 30)
    starts = np.array([t.start for t in ticks])
    assert np.all(np.diff(starts) >= 0.1 - 0.025 - 1e-9)  # never faster than the period allows
    late = starts[starts > 1.2]
    # After the stream stops: one tick per period at deadline + slack, on a fixed grid.
    np.testing.assert_allclose(np.diff(late), 0.1, atol=1e-9)
    assert not any(t.aligned for t in ticks if t.start > 1.2)
    assert loop.stats().rate_hz == pytest.approx(10.0, rel=0.1)


def test_stop_wakes_a_waiting_loop() -> None:
    loop = RateLoop("t", 10.0, MonotonicClock())
    loop.start()
    run_ticks(loop, 1)
    threading.Timer(0.05, loop.stop).start()
    assert loop.wait() is None


def test_rolling_stats_window_and_sim_schedule() -> None:
    stats = RollingStats(window=10)
    for v in range(100):
        stats.add(float(v))
    assert stats.count == 100 and sorted(stats.values()) == list(range(90, 100))
    assert stats.percentile(50) == pytest.approx(94.5)
    sched = SimSchedule(0.2)
    t, due = 0.0, []
    for _ in range(10):
        due.append(sched.due(t))
        t += 0.1  # float noise: 0.30000000000000004 etc.
    assert due == [True, False] * 5


class _Stream:
    """A trigger a test bumps by hand (a claiming loop never waits on it)."""

    def __init__(self) -> None:
        self.arrivals, self.last_arrival = 0, float("nan")

    def wait_arrival(self, after: int, until: float) -> float | None:  # pragma: no cover
        raise AssertionError("a claiming loop does not wait on its trigger")


def test_prewarm_runs_in_the_loop_thread_just_before_each_claimed_tick() -> None:
    clock, events = MonotonicClock(), _Stream()
    loop = RateLoop("ll", 0.05, clock, alignment=Alignment(events, 0.02, 0.01))
    with pytest.raises(ValueError, match="needs claims"):
        loop.enable_prewarm(lambda: None, 0.005)
    loop.enable_claims()
    with pytest.raises(ValueError, match="lead"):
        loop.enable_prewarm(lambda: None, 0.03)  # more than early_s before the deadline
    warm_times: list[float] = []
    ticks: list[tuple[str, float]] = []
    busy, lock = [False], threading.Lock()

    def enter(what: str) -> None:
        with lock:
            assert not busy[0], f"{what} overlapped a tick or a pre-warm"
            busy[0] = True

    def prewarm() -> bool:
        enter("prewarm")
        assert threading.current_thread() is thread
        warm_times.append(clock.now())
        busy[0] = False
        return True

    loop.enable_prewarm(prewarm, 0.005, spin_s=0.02)

    def own_thread() -> None:
        while (tick := loop.wait()) is not None:
            enter("loop tick")
            ticks.append(("loop", tick.start))
            busy[0] = False
            loop.finish(tick)

    thread = threading.Thread(target=own_thread, daemon=True)
    thread.start()
    start = time.monotonic()
    for k in range(1, 15):  # a 20 Hz stream for 0.7 s (real time: the loop's own clock)
        time.sleep(max(0.0, start + k * 0.05 - time.monotonic()))
        events.arrivals += 1
        events.last_arrival = clock.now()
        tick = loop.claim(events.last_arrival)
        if tick is not None:
            enter("claimed tick")
            ticks.append(("claim", tick.start))
            busy[0] = False
            loop.finish(tick)
    loop.stop()
    thread.join(2)
    claims = [t for who, t in ticks if who == "claim"]
    assert len(claims) >= 8
    # Once locked on, a pre-warm precedes each claimed tick within one period of it.
    preceded = 0
    for t in claims[2:]:
        before = [w for w in warm_times if w < t]
        preceded += bool(before) and t - before[-1] < 0.05
    assert preceded >= len(claims[2:]) - 2
    assert loop.prewarms == len(warm_times) <= len(ticks) + 1  # rewarm_s = 0: once a period


def test_prewarm_repeats_while_spinning_and_the_loop_keeps_its_rate_without_events() -> None:
    clock, events = MonotonicClock(), _Stream()
    loop = RateLoop("ll", 0.05, clock, alignment=Alignment(events, 0.02, 0.01))
    loop.enable_claims()
    with pytest.raises(ValueError, match="re-warm"):
        loop.enable_prewarm(lambda: None, 0.005, spin_s=0.01, rewarm_s=-1.0)
    worth = [True]
    loop.enable_prewarm(lambda: worth[0], 0.005, spin_s=0.012, rewarm_s=0.002)

    def own_thread() -> None:
        while (tick := loop.wait()) is not None:
            loop.finish(tick)

    thread = threading.Thread(target=own_thread, daemon=True)
    thread.start()
    assert wait_until(lambda: loop.ticks >= 5)
    spinning_ticks, spinning_warms = loop.ticks, loop.prewarms
    worth[0] = False  # nothing to keep warm (no goal, say): one dry tick a period, no spin
    assert wait_until(lambda: loop.ticks >= spinning_ticks + 5)
    loop.stop()
    thread.join(2)
    assert spinning_ticks >= 5 and loop.aligned_ticks == 0  # no events: deadline + slack ticks
    # Re-warms repeat while spinning: about spin / rewarm + 1 a period, as many as the host
    # runs us for, and more than the once a period of rewarm_s = 0 in any case.
    assert spinning_warms > spinning_ticks + 1
    assert loop.prewarms - spinning_warms <= loop.ticks - spinning_ticks + 1


def test_claimed_ticks_run_in_the_trigger_thread_and_never_overlap() -> None:
    """The latency change the bench measures (loops: claims): events inside the window are
    ticked by the thread that delivered them; without events the loop's own thread ticks at
    deadline + slack; the two never tick at once."""
    clock, events = MonotonicClock(), _Stream()
    loop = RateLoop("ll", 0.05, clock, alignment=Alignment(events, 0.02, 0.01))
    loop.enable_claims()
    busy, log, lock = [False], [], threading.Lock()

    def work(who: str, aligned: bool) -> None:
        with lock:
            assert not busy[0], "two ticks at once"
            busy[0] = True
        time.sleep(0.002)  # a tick's work, long enough for an overlap to show
        log.append((who, aligned))
        busy[0] = False

    def own_thread() -> None:
        while (tick := loop.wait()) is not None:
            work("loop", tick.aligned)
            loop.finish(tick)

    thread = threading.Thread(target=own_thread, daemon=True)
    thread.start()
    start = time.monotonic()
    for k in range(1, 13):  # a 20 Hz event stream for 0.6 s (real time: the loop's own clock)
        time.sleep(max(0.0, start + k * 0.05 - time.monotonic()))
        events.arrivals += 1
        events.last_arrival = clock.now()
        tick = loop.claim(events.last_arrival)
        if tick is not None:
            work("trigger", tick.aligned)
            loop.finish(tick)
    n_events = len(log)
    # The stream stops: the loop keeps ticking on its own thread.
    assert wait_until(lambda: sum(who == "loop" for who, _ in log[n_events:]) >= 3)
    loop.stop()
    thread.join(2)
    claimed = [aligned for who, aligned in log if who == "trigger"]
    assert len(claimed) >= 6 and all(claimed)  # locked on within a few ticks
    assert all(not aligned for who, aligned in log if who == "loop")
    assert sum(who == "loop" for who, _ in log[n_events:]) >= 3
    assert loop.ticks == len(log) and loop.aligned_ticks == len(claimed)
    assert loop.claim(clock.now()) is None  # stopped: nothing more is claimed


def test_between_moves_a_loop_to_midway_between_events_and_keeps_its_rate() -> None:
    """A 5 Hz loop whose grid lands on 10 Hz scans (phase 13 ms, +-2 ms jitter) drifts, 5 ms a
    tick at most, to midway between them and stays there; once the scans stop, its grid
    stays put."""
    clock = FakeClock()
    rng = np.random.default_rng(1)
    times = 0.013 + 0.1 * np.arange(60) + rng.uniform(-0.002, 0.002, 60)  # until ~6 s
    events = Events(clock, list(times))
    loop = RateLoop("pew", 0.2, clock, between=MidpointPhase(events, 0.1, max_step_s=0.005))
    loop.start(at=0.013)  # on top of the first scan
    ticks = run_ticks(loop, 50, lambda tick: clock.advance(0.004))
    starts = np.array([t.start for t in ticks])
    steps = np.diff(starts)
    assert np.all(np.abs(steps - 0.2) <= 0.005 + 1e-9)  # never more than max_step off the rate
    settled = starts[(starts > 2.5) & (starts < 5.9)]
    # Midway: 50 ms after the newest scan (within the scans' own jitter).
    gap = (settled - 0.013) % 0.1
    np.testing.assert_allclose(gap, 0.05, atol=0.0045)
    after = starts[starts > 6.3]  # no scan for two periods: the plain grid again
    np.testing.assert_allclose(np.diff(after), 0.2, atol=1e-9)
    assert loop.overruns == 0


def test_between_is_checked_and_exclusive_with_alignment() -> None:
    clock, events = FakeClock(), _Stream()
    with pytest.raises(ValueError, match="between"):
        MidpointPhase(events, 0.1, max_step_s=0.05)
    with pytest.raises(ValueError, match="not both"):
        RateLoop("x", 0.1, clock, alignment=Alignment(events, 0.02, 0.01),
                 between=MidpointPhase(events, 0.1))  # fmt: skip
    # No event yet: no shift.
    assert MidpointPhase(events, 0.1).shift(1.0, 1.0) == 0.0
    events.last_arrival = 0.95
    assert MidpointPhase(events, 0.1).shift(1.0, 1.0) == pytest.approx(0.0, abs=1e-12)  # midway
    assert MidpointPhase(events, 0.1).shift(1.02, 1.0) == pytest.approx(-0.005)  # clamped
    assert MidpointPhase(events, 0.1).shift(1.0, 1.3) == 0.0  # the newest event is stale

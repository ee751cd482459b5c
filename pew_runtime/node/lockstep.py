"""Lockstep: the runtime driven by the simulator's scans, on simulated time.

One thread handles one scan at a time, in a fixed order (PEW if due, HL if due, then LL), so
the same message sequence gives the same commands; each scan is answered by exactly one
``cmd_wheels`` carrying its stamp. With ``navigation.decisions = "subgoal-end"`` (the default)
PEW and HL run in the step a subgoal ends, as the training env decides and as the real-time
runtime does; with ``"schedule"`` on their :class:`SimSchedule`. The ticks themselves are the
runtime's (:class:`~pew_runtime.node.runtime.Runtime`); this module only orders them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pew_runtime.contract.navigation import TIME_EPS_S
from pew_runtime.node.commands import ZERO
from pew_runtime.wire.validate import validate_stamp

if TYPE_CHECKING:
    from pew_runtime.node.runtime import Runtime


class SimSchedule:
    """Fixed-period due times on a simulated time line (PEW/HL in lockstep mode).

    ``due(now)`` is True at most once per period; missed periods are skipped, like
    :class:`RateLoop` skips overrun deadlines. A tolerance absorbs float noise in sim stamps
    accumulated as ``t += 0.1``.
    """

    TOLERANCE_S = 1e-6

    def __init__(self, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period must be > 0, got {period_s}")
        self.period_s = period_s
        self._next: float | None = None
        self.ticks = 0

    def restart(self) -> None:
        """Make the next ``due`` call true and phase the following periods to it."""
        self._next = None

    def due(self, now: float) -> bool:
        if self._next is None:
            self._next = now
        if now + self.TOLERANCE_S < self._next:
            return False
        skipped = math.floor((now + self.TOLERANCE_S - self._next) / self.period_s) + 1
        self._next += skipped * self.period_s
        self.ticks += 1
        return True


class Lockstep:
    """Drive ``rt`` one scan at a time (``Runtime.sim_step``); PEW and HL on sim-time schedules."""

    def __init__(self, rt: Runtime, pew_period_s: float, hl_period_s: float) -> None:
        self.rt = rt
        self.pew_schedule, self.hl_schedule = SimSchedule(pew_period_s), SimSchedule(hl_period_s)
        self._consumed = 0  # scan arrivals handled
        self._zeroed_at = -math.inf  # the clock stamp of the sim watchdog's last stop
        self._first_clock: float | None = None
        self._image_stamps: list[float] = []

    def step(self, wait_s: float = 0.1) -> bool:
        """Handle the next scan in lockstep (or, with none within ``wait_s``, the sim-time
        watchdog). Returns False once stopped."""
        rt = self.rt
        arrival = rt.inputs.scan.wait_arrival(self._consumed, rt.clock.now() + wait_s)
        if rt._stop.is_set():
            return False
        if arrival is None:
            rt._guarded("sim watchdog", self._watchdog, 0.0, True)
            return True
        self._consumed = rt.inputs.scan.arrivals
        scan = rt.inputs.scan.last_decoded
        if scan is None:  # garbage with no stamp to answer
            rt.counts["sim_undecodable_scans"] += 1
            return True
        if validate_stamp(scan.stamp):  # no Time can carry it: answer zero, sim time stays put
            rt.counts["unencodable_stamps"] += 1
            rt.commands.publish(rt.commands.good_stamp, ZERO)
            return True
        now = scan.stamp
        rt._last_stamp = now  # so that even a fault's zero command answers this scan
        rt.counts["sim_steps"] += 1
        sync_until = rt.clock.now() + rt.config.sim.sync_timeout_s
        # The bridge publishes a step's odometry (and image) before its scan; wait for them in
        # case they travel slower, so what a step sees never depends on arrival timing.
        if rt.inputs.odom.arrivals and not rt.inputs.odom.wait_valid(
            lambda s: s.value.stamp >= now - 1e-9, sync_until
        ):
            rt.counts["sim_odom_unsynced"] += 1
        self._note_image()
        # A goal counts for this step only if it arrived before the step's scan: what a step
        # does is then a function of the arrival order alone (replays reproduce it), not of
        # whether a goal slipped in while the step was under way.
        rt.goals.scan_order = rt.inputs.scan.last_order
        with rt._lock:
            new_goal = rt.goals.poll(now)
        if new_goal:
            # Phase PEW and HL to the goal's first step, so an episode replayed from the same
            # start gets its decisions at the same steps (and PEW values of this episode).
            self.pew_schedule.restart()
            self.hl_schedule.restart()
        if rt.decide_at_subgoal_end:
            # As the training env decides: the moment a subgoal ends, PEW on this step's image
            # and scan, then the HL, then the LL on the new subgoal, all in this one step.
            if rt.decision_due(now):
                if rt.uses_pew:
                    self._wait_image(now, sync_until)
                rt.decide(now)
        else:
            if self.pew_schedule.due(now) and rt.uses_pew:
                self._wait_image(now, sync_until)
                rt._guarded("pew", rt.pew_tick, now, False)
            if self.hl_schedule.due(now):
                rt._guarded("hl", rt.hl_tick, now, True)
        try:
            rt.ll_tick(now, stamp=scan.stamp)
        except Exception as exc:
            rt._fault("ll", exc, stop_robot=True)
        return True

    def _wait_image(self, now: float, until: float) -> None:
        """Wait for the image of the current camera period. A bridge with
        ``--camera-every-step`` (seen as images one LL period apart) sends one every step: then
        wait for this step's own image, since it can arrive after the scan (measured: PEW on
        the previous step's image, turned 0.1 s away, sent an episode another way)."""
        rt = self.rt
        if not rt.inputs.image.arrivals:
            return
        seen = self._image_stamps
        every_step = len(seen) == 2 and seen[1] - seen[0] <= rt.spec.control.ll_period_s + 1e-6
        if every_step:
            earliest = now - TIME_EPS_S
        else:
            earliest = now - 1.0 / rt.spec.camera.rate_hz + 1e-9
        if not rt.inputs.image.wait_valid(lambda s: s.value.stamp >= earliest, until):
            rt.counts["sim_image_unsynced"] += 1

    def _note_image(self) -> None:
        """Keep the last two image stamps seen at steps, to tell the bridge's camera cadence."""
        rt = self.rt
        image = rt.inputs.image.latest()
        if image is not None and (
            not self._image_stamps or image.value.stamp != self._image_stamps[-1]
        ):
            self._image_stamps = [*self._image_stamps[-1:], image.value.stamp]

    def _watchdog(self, _: float) -> None:
        """No scan for a while: stop if sim time (the clock topic) ran past the timeouts, which
        only happens when the bridge runs free instead of waiting for our answers."""
        rt = self.rt
        clock = rt.inputs.clock.latest()
        if clock is None or clock.value.stamp <= self._zeroed_at:
            return
        now = clock.value.stamp
        if self._first_clock is None:
            self._first_clock = now
        _, _, problem = rt._inputs_now(now)
        never = problem.startswith("no valid")
        timeout = min(rt.config.watchdog.scan_timeout_s, rt.config.watchdog.odom_timeout_s)
        if never and now - self._first_clock <= timeout:
            return  # the bridge has not sent its first step yet
        if problem:
            self._zeroed_at = now
            with rt._lock:
                rt.stale_reason = problem
            rt.commands.publish(rt._last_stamp, ZERO)

    # ------------------------------------------------------------------------- diagnostics

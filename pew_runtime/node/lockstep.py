"""Lockstep: the runtime driven by the simulator's scans, on simulated time.

One thread handles one scan at a time, in a fixed order (PEW if due, HL if due, then LL), so
the same message sequence gives the same commands; each scan is answered by exactly one
``cmd_wheels`` carrying its stamp. With ``navigation.decisions = "subgoal-end"`` (the default)
PEW and HL run in the step a subgoal ends, as the training env decides and as the real-time
runtime does; with ``"schedule"`` on their :class:`SimSchedule`. The ticks themselves are the
runtime's (:class:`SteppedRuntime`); this module only orders them.
"""

from __future__ import annotations

import math
from typing import Protocol

from pew_runtime.contract.navigation import TIME_EPS_S
from pew_runtime.contract.spec import Spec
from pew_runtime.node.commands import ZERO, CommandOutput
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.faults import FaultGuard
from pew_runtime.node.inputs import Inputs, Sample
from pew_runtime.node.loops import TimeSource
from pew_runtime.wire.types import Odometry, Scan
from pew_runtime.wire.validate import validate_stamp


class SteppedRuntime(Protocol):
    """What lockstep drives (:class:`~pew_runtime.node.runtime.Runtime`): its ticks and
    decisions, in the order a step sets."""

    @property
    def uses_pew(self) -> bool:
        """The HL takes PEW values (False: an hl-lidar set or DWA, nothing to perceive)."""
        ...

    @property
    def decide_at_subgoal_end(self) -> bool:
        """PEW and HL run in the step a subgoal ends (else on their schedules)."""
        ...

    @property
    def stopping(self) -> bool:
        """``stop()`` has begun: no step may start."""
        ...

    def inputs_now(self, now: float) -> tuple[Sample[Scan] | None, Sample[Odometry] | None, str]:
        """Newest valid scan and odometry, and why they cannot be used ('' if they can)."""
        ...

    def poll_goal(self, now: float, scan_order: int | None = None) -> bool:
        """Take a new goal, if one arrived before the scan numbered ``scan_order``."""
        ...

    def new_time_line(self, reason: str, now: float) -> None:
        """The sim clock went back: drop the goal; nothing of the old line is fresh."""
        ...

    def decision_due(self, now: float) -> bool: ...

    def decide(self, now: float) -> None:
        """PEW, then HL: one decision, each guarded."""
        ...

    def pew_tick(self, now: float) -> None: ...

    def hl_tick(self, now: float) -> None: ...

    def ll_tick(self, now: float, stamp: float | None = None) -> None: ...

    def stop_stale(self, problem: str) -> None:
        """Stale inputs found outside a tick: report ``problem``, command zero."""
        ...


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
    """Drive ``rt`` one scan at a time (``Runtime.sim_step``); PEW and HL on sim-time schedules.

    It reads the runtime's ``inputs``, answers through its ``commands``, guards what it runs
    with its ``faults`` and counts its steps in its ``counts``.
    """

    def __init__(
        self,
        rt: SteppedRuntime,
        *,
        inputs: Inputs,
        commands: CommandOutput,
        faults: FaultGuard,
        counts: dict[str, int],
        clock: TimeSource,
        spec: Spec,
        config: RuntimeConfig,
        pew_period_s: float,
        hl_period_s: float,
    ) -> None:
        self.rt = rt
        self.inputs, self.commands, self.faults, self.counts = inputs, commands, faults, counts
        self.clock, self.spec, self.config = clock, spec, config
        self.pew_schedule, self.hl_schedule = SimSchedule(pew_period_s), SimSchedule(hl_period_s)
        self._consumed = 0  # scan arrivals handled
        self._zeroed_at = -math.inf  # the clock stamp of the sim watchdog's last stop
        self._first_clock: float | None = None
        self._image_stamps: list[float] = []
        self._last_now: float | None = None  # the previous step's time

    def step(self, wait_s: float = 0.1) -> bool:
        """Handle the next scan in lockstep (or, with none within ``wait_s``, the sim-time
        watchdog). Returns False once stopped."""
        rt, inputs, counts, faults = self.rt, self.inputs, self.counts, self.faults
        arrival = inputs.scan.wait_arrival(self._consumed, self.clock.now() + wait_s)
        if rt.stopping:
            return False
        if arrival is None:
            faults.run("sim watchdog", self._watchdog, 0.0, True)
            return True
        self._consumed = inputs.scan.arrivals
        scan = inputs.scan.last_decoded
        if scan is None:  # garbage with no stamp to answer
            counts["sim_undecodable_scans"] += 1
            return True
        if validate_stamp(scan.stamp):  # no Time can carry it: answer zero, sim time stays put
            counts["unencodable_stamps"] += 1
            self.commands.publish(self.commands.good_stamp, ZERO)
            return True
        now = scan.stamp
        self.commands.answer_stamp = now  # so that even a fault's zero command answers this scan
        counts["sim_steps"] += 1
        if self._last_now is not None and now < self._last_now - TIME_EPS_S:
            self._restart(now)
        self._last_now = now
        sync_until = self.clock.now() + self.config.sim.sync_timeout_s
        # The bridge publishes a step's odometry (and image) before its scan; wait for them in
        # case they travel slower, so what a step sees never depends on arrival timing.
        if inputs.odom.arrivals and not inputs.odom.wait_valid(
            lambda s: s.value.stamp >= now - 1e-9, sync_until
        ):
            counts["sim_odom_unsynced"] += 1
        self._note_image()
        # A goal counts for this step only if it arrived before the step's scan: what a step
        # does is then a function of the arrival order alone (replays reproduce it), not of
        # whether a goal slipped in while the step was under way.
        if rt.poll_goal(now, scan_order=inputs.scan.last_order):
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
                faults.run("pew", rt.pew_tick, now, False)
            if self.hl_schedule.due(now):
                faults.run("hl", rt.hl_tick, now, True)
        try:
            rt.ll_tick(now, stamp=scan.stamp)
        except Exception as exc:
            faults.fault("ll", exc, stop_robot=True)
        return True

    def _restart(self, now: float) -> None:
        """The simulator's clock went back (a reset): a new time line. Every stream takes its
        next sample as the start of a new line, nothing stamped on the old one counts as fresh
        (commands are zero until new data comes), and the goal is dropped."""
        last = self._last_now
        self.inputs.restart_time_lines()
        self.pew_schedule.restart()
        self.hl_schedule.restart()
        self._image_stamps = []
        self._zeroed_at, self._first_clock = -math.inf, None
        self.rt.new_time_line(
            f"sim clock went back from {last:.6g} s to {now:.6g} s (a simulator reset): goal "
            "dropped, waiting for a new one",
            now,
        )

    def _wait_image(self, now: float, until: float) -> None:
        """Wait for the image of the current camera period. A bridge with
        ``--camera-every-step`` (seen as images one LL period apart) sends one every step: then
        wait for this step's own image, since it can arrive after the scan (measured: PEW on
        the previous step's image, turned 0.1 s away, sent an episode another way)."""
        image = self.inputs.image
        if not image.arrivals:
            return
        seen = self._image_stamps
        every_step = len(seen) == 2 and seen[1] - seen[0] <= self.spec.control.ll_period_s + 1e-6
        if every_step:
            earliest = now - TIME_EPS_S
        else:
            earliest = now - 1.0 / self.spec.camera.rate_hz + 1e-9
        if not image.wait_valid(lambda s: s.value.stamp >= earliest, until):
            self.counts["sim_image_unsynced"] += 1

    def _note_image(self) -> None:
        """Keep the last two image stamps seen at steps, to tell the bridge's camera cadence."""
        image = self.inputs.image.latest()
        if image is not None and (
            not self._image_stamps or image.value.stamp != self._image_stamps[-1]
        ):
            self._image_stamps = [*self._image_stamps[-1:], image.value.stamp]

    def _watchdog(self, _: float) -> None:
        """No scan for a while: stop if sim time (the clock topic) ran past the timeouts, which
        only happens when the bridge runs free instead of waiting for our answers."""
        clock = self.inputs.clock.latest()
        if clock is None or clock.value.stamp <= self._zeroed_at:
            return
        now = clock.value.stamp
        if self._first_clock is None:
            self._first_clock = now
        _, _, problem = self.rt.inputs_now(now)
        never = problem.startswith("no valid")
        wd = self.config.watchdog
        timeout = min(wd.scan_timeout_s, wd.odom_timeout_s)
        if never and now - self._first_clock <= timeout:
            return  # the bridge has not sent its first step yet
        if problem:
            self._zeroed_at = now
            self.rt.stop_stale(problem)

"""How the sim thread advances: the real-time loop, the lockstep loop, and their inbox.

Real time steps the physics on the wall clock and applies the newest command; lockstep
publishes a scan, waits (up to ``lockstep_timeout_s``) for the command stamped with it, then
runs one control period (``docs/bridge.md``: the lockstep contract). Zenoh callbacks only
drop commands and queries into the :class:`Inbox`; the loops take them out between steps.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from pew_runtime.wire.codec import decode
from pew_runtime.wire.types import DecodeError, WheelCommand
from sim_bridge.bridge.config import BridgeStats
from sim_bridge.bridge.episodes import Episodes

# Falling further behind the wall-clock schedule than this means the machine cannot keep up
# (or a world reload blocked the loop): re-anchor instead of racing through a backlog of steps,
# which would publish a burst of stale-in-wall-time sensor data.
MAX_LAG_S = 0.25
# Longest single wait in the loops, so a stop request set from a signal handler (which only
# flips a flag, see SimLoop.request_stop) is noticed promptly.
_WAIT_SLICE_S = 0.05

Queries = list[tuple[str, zenoh.Query]]  # (kind, query): kind "reset" or "status"


class Inbox:
    """What zenoh callbacks hand to the sim thread: decoded commands and pending queries.

    Callbacks put and never block; the sim thread takes. ``commands_received`` and
    ``bad_commands`` (undecodable or non-finite) count every command payload put.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._commands: deque[WheelCommand] = deque(maxlen=64)
        self._queries: deque[tuple[str, zenoh.Query]] = deque()
        self.bad_commands = 0
        self.commands_received = 0

    def put_command(self, payload: bytes) -> None:
        try:
            cmd = decode(WheelCommand, payload)
        except DecodeError:
            cmd = None
        with self._cond:
            self.commands_received += 1
            if cmd is None or not (math.isfinite(cmd.left) and math.isfinite(cmd.right)):
                self.bad_commands += 1
            else:
                self._commands.append(cmd)
            self._cond.notify_all()

    def put_query(self, kind: str, query: zenoh.Query) -> None:
        with self._cond:
            self._queries.append((kind, query))
            self._cond.notify_all()

    def take(self) -> tuple[list[WheelCommand], Queries]:
        """Every command and query waiting, oldest first; the inbox is left empty."""
        with self._cond:
            commands, queries = list(self._commands), list(self._queries)
            self._commands.clear()
            self._queries.clear()
            return commands, queries

    def take_queries(self) -> Queries:
        """Every query waiting, oldest first; commands stay where they are."""
        with self._cond:
            queries = list(self._queries)
            self._queries.clear()
            return queries

    def wait(self, timeout: float) -> None:
        """Until something arrives, a :meth:`wake`, or ``timeout`` (capped, see _WAIT_SLICE_S)."""
        with self._cond:
            if not self._commands and not self._queries:
                self._cond.wait(min(max(timeout, 0.0), _WAIT_SLICE_S))

    def wake(self) -> None:
        """End every :meth:`wait` now (a stop)."""
        with self._cond:
            self._cond.notify_all()


class SimLoop:
    """How the sim thread advances, until :meth:`request_stop`; one subclass per mode.

    It is handed all it touches: the ``inbox`` the zenoh callbacks fill, the ``episodes`` whose
    physics it steps and drives, the counters, and three calls into the node:
    ``publish_due(force_scan)`` publishes the sensors due now and returns their stamp,
    ``diagnostics()`` publishes diagnostics when their period is up, and ``answer(queries)``
    answers ``sim/reset`` and ``sim/status`` queries. ``command_timeout_s`` is how many wall
    seconds the loop waits for a command before it zeroes the wheels (each mode says which).
    """

    def __init__(
        self,
        inbox: Inbox,
        episodes: Episodes,
        stats: BridgeStats,
        *,
        publish_due: Callable[[bool], float],
        diagnostics: Callable[[], None],
        answer: Callable[[Queries], None],
        command_timeout_s: float,
    ) -> None:
        self._inbox = inbox
        self._episodes = episodes
        self._stats = stats
        self._publish_due = publish_due
        self._diagnostics = diagnostics
        self._answer = answer
        self._command_timeout_s = command_timeout_s
        self._stop = False

    def run(self) -> None:
        """Advance the sim until :meth:`request_stop`."""
        raise NotImplementedError

    def request_stop(self) -> None:
        """End :meth:`run` soon. Only flips a flag, so it is safe in a signal handler."""
        self._stop = True

    def episode_started(self) -> None:
        """A reset placed the robot and moved the clock (called on the sim thread)."""

    def episode_ended(self) -> None:
        """The episode ended and the wheels were zeroed (called on the sim thread)."""

    def _sync_inbox_counters(self) -> None:
        self._stats.commands_received = self._inbox.commands_received
        self._stats.bad_commands = self._inbox.bad_commands


class RealtimeLoop(SimLoop):
    """Physics on the wall clock; the newest command drives the wheels until
    ``command_timeout_s`` wall seconds pass without one (``cmd_timeout_s``), which zeroes them,
    counted once per silence."""

    _last_command_wall: float | None = None  # None: no command since the last zeroing
    _reanchor = True  # re-anchor sim time to the wall clock at the next step

    def episode_started(self) -> None:
        self._last_command_wall = None
        self._reanchor = True

    def episode_ended(self) -> None:
        self._last_command_wall = None

    def run(self) -> None:
        episodes, stats = self._episodes, self._stats
        dt = episodes.sim.time_step
        anchor_wall, anchor_sim = time.monotonic(), episodes.now
        while not self._stop:
            if self._reanchor:
                anchor_wall, anchor_sim, self._reanchor = time.monotonic(), episodes.now, False
            self._publish_due(False)
            deadline = anchor_wall + (episodes.now + dt - anchor_sim)
            self._sleep_until(deadline)
            if self._stop or self._reanchor:
                continue  # a reset moved the clock: re-anchor before stepping on
            late = time.monotonic() - deadline
            stats.max_late_s = max(stats.max_late_s, late)
            if late > MAX_LAG_S:
                stats.slips += 1
                self._reanchor = True
            self._check_command_timeout()
            episodes.step()
            self._diagnostics()

    def _sleep_until(self, deadline: float) -> None:
        while not self._stop:
            self._service_inbox()
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._reanchor:
                return
            self._inbox.wait(remaining)

    def _service_inbox(self) -> None:
        """Apply the newest command and answer the queries."""
        commands, queries = self._inbox.take()
        self._sync_inbox_counters()
        if commands:
            self._episodes.drive(commands[-1])
            if not self._episodes.episode.state.terminal:  # ignored commands cannot time out
                self._last_command_wall = time.monotonic()
        self._answer(queries)

    def _check_command_timeout(self) -> None:
        last = self._last_command_wall
        if last is not None and time.monotonic() - last > self._command_timeout_s:
            self._episodes.hold()
            self._stats.command_timeouts += 1
            self._last_command_wall = None  # one timeout per silence, not one per tick


class LockstepLoop(SimLoop):
    """Scan, then the command stamped with it (or, after ``command_timeout_s`` wall seconds:
    ``lockstep_timeout_s``, zeroed wheels and a counted timeout), then one control period of
    physics: the lockstep contract.

    A reset is noticed by the episode id changing while the loop waits, which voids the scan.
    The answer to a new episode's first scan only starts it (:meth:`Episodes.begin`).
    """

    _greeting = False  # the next answered scan is a new episode's first

    def episode_started(self) -> None:
        self._greeting = True

    def run(self) -> None:
        episodes = self._episodes
        while not self._stop:
            self._answer(self._inbox.take_queries())  # commands wait for the scan they answer
            stamp = self._publish_due(True)
            answered, command = self._await_answer(stamp)
            if not answered:
                continue  # stopped, or a reset voided this scan: publish the new state
            if self._greeting:
                self._greeting = False
                episodes.begin()
                self._stats.periods += 1
                continue
            episodes.drive(command)
            for _ in range(episodes.steps_per_period):
                episodes.step()
            self._stats.periods += 1
            self._diagnostics()

    def _await_answer(self, stamp: float) -> tuple[bool, WheelCommand | None]:
        """(True, command) for the answer to ``stamp``, (True, None) on timeout (counted),
        (False, None) when stopped or when a reset voided the scan."""
        deadline = time.monotonic() + self._command_timeout_s
        episode_id = self._episodes.episode.id
        while not self._stop:
            commands, queries = self._inbox.take()
            self._sync_inbox_counters()
            answer = None
            for cmd in commands:
                if answer is None and cmd.stamp == stamp:
                    answer = cmd
                else:
                    self._stats.stale_commands += 1
            self._answer(queries)
            if self._episodes.episode.id != episode_id:
                return False, None
            if answer is not None:
                return True, answer
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._stats.command_timeouts += 1
                return True, None
            self._inbox.wait(remaining)
        return False, None

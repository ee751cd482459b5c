"""How the sim thread advances: the real-time loop, the lockstep loop, and their inbox.

Real time steps the physics on the wall clock and applies the newest command; lockstep
publishes a scan, waits (up to ``lockstep_timeout_s``) for the command stamped with it, then
runs one control period (``docs/bridge.md``: the lockstep contract). Zenoh callbacks only
drop commands and queries into the :class:`_Inbox`; the loops take them out between steps.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import zenoh

from pew_runtime.wire.codec import decode
from pew_runtime.wire.types import DecodeError, WheelCommand
from sim_bridge.bridge.config import BridgeConfig, BridgeStats
from sim_bridge.bridge.episodes import _Episode
from sim_bridge.bridge.sim_backend import SimBackend

# Falling further behind the wall-clock schedule than this means the machine cannot keep up
# (or a world reload blocked the loop): re-anchor instead of racing through a backlog of steps,
# which would publish a burst of stale-in-wall-time sensor data.
MAX_LAG_S = 0.25
# Longest single wait in the loops, so a stop request set from a signal handler (which only
# flips a flag, see Bridge.request_stop) is noticed promptly.
_WAIT_SLICE_S = 0.05


@dataclass
class _Inbox:
    """What zenoh callbacks hand to the sim thread: decoded commands and pending queries."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    commands: deque[WheelCommand] = field(default_factory=lambda: deque(maxlen=64))
    queries: deque[tuple[str, zenoh.Query]] = field(default_factory=deque)
    bad_commands: int = 0
    commands_received: int = 0

    def put_command(self, payload: bytes) -> None:
        try:
            cmd = decode(WheelCommand, payload)
        except DecodeError:
            cmd = None
        with self.cond:
            self.commands_received += 1
            if cmd is None or not (math.isfinite(cmd.left) and math.isfinite(cmd.right)):
                self.bad_commands += 1
            else:
                self.commands.append(cmd)
            self.cond.notify_all()

    def put_query(self, kind: str, query: zenoh.Query) -> None:
        with self.cond:
            self.queries.append((kind, query))
            self.cond.notify_all()

    def take(self) -> tuple[list[WheelCommand], list[tuple[str, zenoh.Query]]]:
        with self.cond:
            commands, queries = list(self.commands), list(self.queries)
            self.commands.clear()
            self.queries.clear()
            return commands, queries

    def wait(self, timeout: float) -> None:
        """Until something arrives, a notify, or ``timeout`` (capped, see _WAIT_SLICE_S)."""
        with self.cond:
            if not self.commands and not self.queries:
                self.cond.wait(min(max(timeout, 0.0), _WAIT_SLICE_S))


class _Loops:
    """The sim thread's loops and command handling (a part of ``Bridge``).

    The annotations below are what it shares with the rest of
    :class:`sim_bridge.bridge.node.Bridge`,
    which sets them in ``__init__`` and provides the methods annotated as callables.
    """

    config: BridgeConfig
    stats: BridgeStats
    sim: SimBackend | None
    episode: _Episode
    _inbox: _Inbox
    _stop: bool
    _reanchor: bool
    _last_command_wall: float | None
    _steps_per_period: int
    _publish_due: Callable[..., float]
    _physics_step: Callable[[], None]
    _maybe_diagnostics: Callable[[], None]
    _answer_queries: Callable[[list[tuple[str, zenoh.Query]]], None]

    if TYPE_CHECKING:  # Bridge's read-only clock (a plain annotation would declare it writable)

        @property
        def now(self) -> float: ...

    def _run_realtime(self) -> None:
        assert self.sim is not None
        dt = self.sim.time_step
        anchor_wall, anchor_sim = time.monotonic(), self.now
        while not self._stop:
            if self._reanchor:
                anchor_wall, anchor_sim, self._reanchor = time.monotonic(), self.now, False
            self._publish_due()
            deadline = anchor_wall + (self.now + dt - anchor_sim)
            self._sleep_until(deadline)
            if self._stop or self._reanchor:
                continue  # a reset moved the clock: re-anchor before stepping on
            late = time.monotonic() - deadline
            self.stats.max_late_s = max(self.stats.max_late_s, late)
            if late > MAX_LAG_S:
                self.stats.slips += 1
                self._reanchor = True
            self._check_command_timeout()
            self._physics_step()
            self._maybe_diagnostics()

    def _sleep_until(self, deadline: float) -> None:
        while not self._stop:
            self._service_inbox()
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._reanchor:
                return
            self._inbox.wait(remaining)

    def _run_lockstep(self) -> None:
        while not self._stop:
            self._service_inbox()
            stamp = self._publish_due(force_scan=True)
            answered, command = self._await_answer(stamp)
            if not answered:
                continue  # stopped, or a reset voided this scan: publish the new state
            self._apply(command)
            for _ in range(self._steps_per_period):
                self._physics_step()
            self.stats.periods += 1
            self._maybe_diagnostics()

    def _await_answer(self, stamp: float) -> tuple[bool, WheelCommand | None]:
        """(True, command) for the answer to ``stamp``, (True, None) on timeout (counted),
        (False, None) when stopped or when a reset voided the scan."""
        deadline = time.monotonic() + self.config.lockstep_timeout_s
        episode_id = self.episode.id
        while not self._stop:
            commands, queries = self._inbox.take()
            self._sync_inbox_counters()
            answer = None
            for cmd in commands:
                if answer is None and cmd.stamp == stamp:
                    answer = cmd
                else:
                    self.stats.stale_commands += 1
            self._answer_queries(queries)
            if self.episode.id != episode_id:
                return False, None
            if answer is not None:
                return True, answer
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.stats.command_timeouts += 1
                return True, None
            self._inbox.wait(remaining)
        return False, None

    # ------------------------------------------------------------------------------ inbox
    def _sync_inbox_counters(self) -> None:
        self.stats.commands_received = self._inbox.commands_received
        self.stats.bad_commands = self._inbox.bad_commands

    def _service_inbox(self) -> None:
        """Real-time mode applies the newest command; lockstep leaves commands for the wait."""
        if self.config.lockstep:
            with self._inbox.cond:
                queries = list(self._inbox.queries)
                self._inbox.queries.clear()
            self._answer_queries(queries)
            return
        commands, queries = self._inbox.take()
        self._sync_inbox_counters()
        if commands:
            self._apply(commands[-1])
            if not self.episode.state.terminal:  # ignored commands cannot time out either
                self._last_command_wall = time.monotonic()
        self._answer_queries(queries)

    def _apply(self, command: WheelCommand | None) -> None:
        assert self.sim is not None
        if command is None or self.episode.state.terminal:
            self.sim.set_wheel_speeds(0.0, 0.0)  # an ended episode holds the robot still
        else:
            self.sim.set_wheel_speeds(command.left, command.right)

    def _check_command_timeout(self) -> None:
        last = self._last_command_wall
        if last is not None and time.monotonic() - last > self.config.cmd_timeout_s:
            assert self.sim is not None
            self.sim.set_wheel_speeds(0.0, 0.0)
            self.stats.command_timeouts += 1
            self._last_command_wall = None  # one timeout per silence, not one per tick

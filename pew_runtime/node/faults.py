"""The runtime's fault guard: every error inside a loop is caught, counted and kept, so a loop
survives anything its inputs or models do; one in the LL or HL also fails the goal and
commands zero at once (a PEW error only starves the HL of fresh values)."""

from __future__ import annotations

from collections.abc import Callable

from pew_runtime.node.commands import CommandOutput


class FaultGuard:
    """Run ticks so that no error escapes them (:meth:`run`), counting each in
    ``counts["errors"]`` and keeping the newest as :attr:`last_error`.

    ``fail_goal(reason)`` ends the current goal (the runtime takes its own lock there);
    ``commands`` sends the zero, answering the scan the commands answer now.
    """

    def __init__(
        self, counts: dict[str, int], fail_goal: Callable[[str], None], commands: CommandOutput
    ) -> None:
        self._counts, self._fail_goal, self._commands = counts, fail_goal, commands
        self.last_error = ""
        self.last_prewarm_error = ""  # the LL pre-warm's own (a warm-up, not a loop's error)

    def fault(self, where: str, exc: BaseException, *, stop_robot: bool) -> None:
        """Count an error; with ``stop_robot`` (LL, HL) also fail the goal and command zero."""
        self._counts["errors"] += 1
        self.last_error = f"{where}: {type(exc).__name__}: {exc}"
        if not stop_robot:
            return
        self._fail_goal(f"error in {where}: {exc}")
        try:
            self._commands.publish_zero()
        except Exception as publish_exc:  # the session is gone; nothing more can be sent
            self.last_error += f" (and zero command failed: {publish_exc})"

    def run(self, where: str, fn: Callable[[float], None], now: float, stop_robot: bool) -> None:
        """``fn(now)``; an error in it goes to :meth:`fault`."""
        try:
            fn(now)
        except Exception as exc:  # a loop must survive anything its inputs or models do
            self.fault(where, exc, stop_robot=stop_robot)

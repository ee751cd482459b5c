"""Start, wait for, record and stop the stack's processes: one way, for every caller.

``pew-nav demo``, ``pew-nav eval --through-runtime``, ``pew-nav bench`` and the tests all run
the sim bridge (``pew-nav sim``), the onboard runtime (``pew-nav run``) and sometimes helper
processes side by side on loopback zenoh. :class:`Launcher` is what they share:

* **start**: each child gets its own log file (stdout and stderr, unbuffered), so a failure can
  quote the tail of the process that failed and not a mix of all of them;
* **ready**: a child is ready on a real signal, never after a fixed sleep: a line it prints
  (``start(..., ready_line=...)``; the bridge prints ``listening on`` once its session is open)
  or a zenoh message (:meth:`Launcher.wait_for`, :meth:`Launcher.wait_for_message`; the runtime
  is up once it answered a scan with ``cmd_wheels``). Every wait also watches the children: one
  that exits early is a :class:`LaunchError` naming it, its exit status and its log's tail;
* **record**: :class:`Recorder` keeps every message on some keys, decoded, with its arrival
  time, for the checks that follow;
* **stop**: on every way out of the ``with`` block (an error, Ctrl-C, SIGTERM to this process,
  a child that died) each child still running gets SIGTERM (the bridge and the runtime stop
  cleanly on it: the runtime's last message is a zero command), then SIGKILL after
  ``stop_timeout_s``; every child is waited for, so none is left behind.

It sits in ``sim_bridge`` because the bridge is one of the processes it starts and every caller
(sim_bridge, training, benchmarks, tests) may import sim_bridge; it imports only the standard
library, zenoh and ``pew_runtime`` (no pybullet), so the torch-free benchmarks can use it too.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from pew_runtime.wire.codec import decode
from pew_runtime.wire.types import DecodeError

TAIL_CHARS = 800  # of a failed child's log, in its error
BRIDGE_READY = "listening on tcp/"  # what pew-nav sim prints once its session is open
# Wall seconds a lockstep bridge started by the stack waits for an answer before it applies zero
# wheels (pew-nav sim --lockstep-timeout). A live runtime answers in milliseconds, but a timeout
# changes the episode, so on a busy machine the run would no longer repeat: be generous.
LOCKSTEP_TIMEOUT_S = 10.0


class LaunchError(RuntimeError):
    """A child exited early or was not ready in time; the message says which and why."""


def pew_nav(*args: str) -> list[str]:
    """argv of ``pew-nav ARGS`` run by this interpreter (no console script needed)."""
    return [sys.executable, "-m", "pew_runtime.cli.dispatch", *args]


@dataclass
class Child:
    """One started process and its log."""

    name: str
    proc: subprocess.Popen
    log: Path
    expected_exit: bool = False  # stopped or killed on purpose: not a failure

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def running(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        """Everything it wrote so far (stdout and stderr)."""
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, chars: int = TAIL_CHARS) -> str:
        return self.output().strip()[-chars:]

    def exit_text(self) -> str:
        tail = self.tail()
        return f"{self.name} exited with {self.returncode}" + (f": {tail}" if tail else "")

    def wait(self, timeout_s: float) -> int:
        """Its exit status once it ends (``subprocess.TimeoutExpired`` after ``timeout_s``)."""
        return self.proc.wait(timeout_s)

    def signal(self, signum: int) -> None:
        if self.running():
            self.proc.send_signal(signum)


class Launcher:
    """Children started under one ``with`` block, all gone at its end (see the module doc).

    ``log_dir``: where the children's logs go (kept); by default a temporary directory that is
    removed on exit.
    """

    def __init__(self, log_dir: Path | None = None, *, stop_timeout_s: float = 10.0) -> None:
        self.children: list[Child] = []
        self.stop_timeout_s = stop_timeout_s
        self._tmp: tempfile.TemporaryDirectory | None = None
        if log_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="pew_launch_")
            log_dir = Path(self._tmp.name)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._previous_sigterm: Any = None
        self._closed = False

    # -- lifetime ---------------------------------------------------------------------------

    def __enter__(self) -> Launcher:
        # SIGTERM to this process would end it without unwinding: the children would outlive
        # it. Turn it into an exception (like Ctrl-C's KeyboardInterrupt) while we hold them,
        # unless the program has its own handler.
        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
                self._previous_sigterm = signal.signal(signal.SIGTERM, _raise_on_sigterm)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """SIGTERM every running child (newest first), wait, SIGKILL what is left, wait."""
        if self._closed:
            return
        self._closed = True
        try:
            for child in reversed(self.children):
                child.expected_exit = True
                child.signal(signal.SIGTERM)
            deadline = time.monotonic() + self.stop_timeout_s
            try:
                for child in self.children:
                    _wait_or_kill(child.proc, max(0.0, deadline - time.monotonic()))
            except BaseException:  # a second Ctrl-C while waiting: no more patience
                for child in self.children:
                    if child.running():
                        child.proc.kill()
                    child.proc.wait()
                raise
        finally:
            if self._previous_sigterm is not None:
                signal.signal(signal.SIGTERM, self._previous_sigterm)
                self._previous_sigterm = None
            if self._tmp is not None:
                self._tmp.cleanup()

    # -- children ---------------------------------------------------------------------------

    def start(
        self,
        name: str,
        argv: Sequence[str],
        *,
        cwd: Path | None = None,
        env: dict[str, str] | None = None,
        ready_line: str | None = None,
        timeout_s: float = 60.0,
        log: str | None = None,
        runs_to_end: bool = False,
    ) -> Child:
        """Start ``argv``; with ``ready_line``, return once its output contains that text.

        Its output goes to ``log_dir / log`` (default: named after ``name``). ``runs_to_end``:
        a command expected to exit by itself (wait with :meth:`Child.wait`), so its exit is no
        failure for :meth:`check` and the waits."""
        if self._closed:
            raise LaunchError("the launcher is closed")
        log_path = self.log_dir / (log or f"{_file_name(name)}-{len(self.children)}.log")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        with open(log_path, "wb") as fh:  # the child keeps its own descriptor
            proc = subprocess.Popen(
                list(argv),
                cwd=cwd,
                env=full_env,
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
            )
        child = Child(name, proc, log_path, expected_exit=runs_to_end)
        self.children.append(child)
        if ready_line is not None:
            self.wait_line(child, ready_line, timeout_s)
        return child

    def wait_line(self, child: Child, text: str, timeout_s: float = 60.0) -> None:
        """Return once ``child`` printed ``text`` (children started together start faster:
        start them all, then wait for each)."""
        self.wait_for(lambda: text in child.output(), f"{child.name} did not print {text!r}",
                      timeout_s)  # fmt: skip

    def stop(
        self, child: Child, timeout_s: float | None = None, signum: int = signal.SIGTERM
    ) -> int:
        """SIGTERM (or ``signum``) one child and wait for it (SIGKILL after ``timeout_s``);
        its exit status."""
        child.expected_exit = True
        child.signal(signum)
        _wait_or_kill(child.proc, self.stop_timeout_s if timeout_s is None else timeout_s)
        return child.proc.returncode

    def kill(self, child: Child) -> int:
        """SIGKILL one child (no clean shutdown: a crash) and wait for it."""
        child.expected_exit = True
        if child.running():
            child.proc.kill()
        return child.proc.wait(self.stop_timeout_s)

    def dead(self) -> Child | None:
        """The first child that exited without being told to, if any."""
        for child in self.children:
            if not child.expected_exit and child.returncode is not None:
                return child
        return None

    def check(self, what: str = "a process exited") -> None:
        """LaunchError if a child exited without being told to."""
        if (child := self.dead()) is not None:
            raise LaunchError(f"{what}: {child.exit_text()}")

    def wait_for(
        self, predicate: Callable[[], object], what: str, timeout_s: float, poll_s: float = 0.05
    ) -> None:
        """Return once ``predicate()`` is true; LaunchError if a child exits first or on timeout.

        ``what`` says what failed ("the runtime never answered a scan"); the error adds the
        child that exited, or on a timeout the tail of every child's log.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate():
                return
            self.check(what)
            if time.monotonic() > deadline:
                logs = "; ".join(
                    f"{c.name} ({'running' if c.running() else f'exit {c.returncode}'}): "
                    f"{c.tail(TAIL_CHARS // 2) or '(no output)'}"
                    for c in self.children
                )
                raise LaunchError(f"{what} within {timeout_s:g} s; {logs}")
            time.sleep(poll_s)

    def wait_for_message(
        self, session: zenoh.Session, key: str, what: str, timeout_s: float
    ) -> zenoh.Sample:
        """The first sample on ``key`` (declared here), watching the children meanwhile."""
        got: list[zenoh.Sample] = []
        sub = session.declare_subscriber(key, lambda s: got.append(s) if not got else None)
        try:
            self.wait_for(lambda: got, what, timeout_s)
        finally:
            sub.undeclare()
        return got[0]


class Recorder:
    """Every message on some keys, decoded, with its arrival time (``time.monotonic()``).

    ``topics``: name -> (key expression, message type; None keeps the raw bytes). Callbacks only
    decode and append under a lock (nothing blocks zenoh's threads); an undecodable payload is
    counted in ``undecodable`` and otherwise ignored.
    """

    def __init__(self, session: zenoh.Session, topics: dict[str, tuple[str, type | None]]) -> None:
        self.got: dict[str, list[tuple[float, Any]]] = {name: [] for name in topics}
        self.undecodable = 0
        self.lock = threading.Lock()
        self._subs = []
        for name, (key, kind) in topics.items():

            def on_sample(sample: zenoh.Sample, name: str = name, kind: Any = kind) -> None:
                now = time.monotonic()
                payload = sample.payload.to_bytes()
                try:
                    msg = payload if kind is None else decode(kind, payload)
                except DecodeError:
                    with self.lock:
                        self.undecodable += 1
                    return
                with self.lock:
                    self.got[name].append((now, msg))

            self._subs.append(session.declare_subscriber(key, on_sample))

    def __getitem__(self, name: str) -> list[tuple[float, Any]]:
        with self.lock:
            return list(self.got[name])

    def count(self, name: str) -> int:
        with self.lock:
            return len(self.got[name])

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subs = []


def _raise_on_sigterm(signum: int, _frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def _wait_or_kill(proc: subprocess.Popen, timeout_s: float) -> None:
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _file_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "child"


__all__ = [
    "BRIDGE_READY",
    "Child",
    "LaunchError",
    "Launcher",
    "Recorder",
    "pew_nav",
]

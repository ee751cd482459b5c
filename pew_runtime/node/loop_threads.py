"""The runtime's threads in real time: each runs one :class:`~pew_runtime.node.loops.RateLoop`'s
ticks through the fault guard, so no error ends a thread."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

from pew_runtime.node.faults import FaultGuard
from pew_runtime.node.loops import RateLoop

BACKGROUND_NICE = 10  # PEW and diagnostics threads: below the LL path (see lower_thread_priority)


class LoopThreads:
    """Daemon threads named ``pew-<name>``; ``faults`` guards every tick they run."""

    def __init__(self, faults: FaultGuard) -> None:
        self._faults = faults
        self._threads: list[threading.Thread] = []

    def spawn(self, name: str, body: Callable[[], None]) -> None:
        t = threading.Thread(target=body, name=f"pew-{name}", daemon=True)
        self._threads.append(t)
        t.start()

    def run_loop(
        self,
        loop: RateLoop,
        fn: Callable[[float], None],
        stop_robot: bool,
        nice: int = 0,
        cpus: tuple[int, ...] = (),
    ) -> None:
        """A thread that calls ``fn(tick start)`` at each of ``loop``'s ticks until it stops,
        at ``nice`` above the process's priority and on ``cpus`` (all if empty)."""
        faults = self._faults

        def body() -> None:
            if nice:
                lower_thread_priority(nice)
            if cpus:
                try:
                    os.sched_setaffinity(0, cpus)  # from inside a thread: that thread only
                except (AttributeError, OSError) as exc:  # run_cli refuses bad CPUs up front
                    faults.fault(f"{loop.name} cpus", exc, stop_robot=False)
            while (tick := loop.wait()) is not None:
                try:
                    faults.run(loop.name, fn, tick.start, stop_robot)
                finally:
                    loop.finish(tick)

        self.spawn(loop.name, body)

    def join(self, timeout_s: float) -> None:
        """Wait for every thread, ``timeout_s`` in all."""
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))

    @property
    def alive(self) -> bool:
        return all(t.is_alive() for t in self._threads)


def lower_thread_priority(nice: int) -> None:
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

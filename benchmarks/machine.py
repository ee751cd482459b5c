"""The machine and a process, as benchmarks report them: CPU, cores, load, versions, and a
process's CPU time and memory from ``/proc``.

psutil is not a dependency, so ``/proc/PID/stat`` and ``/proc/PID/status`` are read directly
(Linux only; the fields are None elsewhere). numpy and onnxruntime only: the torch-free
end-to-end benchmark (``benchmarks.bench_e2e``) and ``pew-nav bench`` use it.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import platform
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

# ----------------------------------------------------------------------------------------------
# A process: CPU and memory from /proc
# ----------------------------------------------------------------------------------------------


@dataclass
class ProcSample:
    wall: float
    cpu_s: float | None  # utime + stime of every thread
    rss_kb: int | None
    hwm_kb: int | None  # peak RSS so far


def proc_sample(pid: int) -> ProcSample:
    wall = time.monotonic()
    cpu_s = rss = hwm = None
    try:
        with open(f"/proc/{pid}/stat") as fh:
            # comm (field 2) may contain spaces: split after its closing parenthesis.
            fields = fh.read().rsplit(")", 1)[1].split()
        cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1])
                elif line.startswith("VmHWM:"):
                    hwm = int(line.split()[1])
    except (OSError, IndexError, ValueError):
        pass  # not Linux, or the process is gone
    return ProcSample(wall, cpu_s, rss, hwm)


def cpu_percent(a: ProcSample, b: ProcSample) -> float | None:
    if a.cpu_s is None or b.cpu_s is None or b.wall <= a.wall:
        return None
    return 100.0 * (b.cpu_s - a.cpu_s) / (b.wall - a.wall)


# ----------------------------------------------------------------------------------------------
# Machine
# ----------------------------------------------------------------------------------------------


def cpu_model() -> str:
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _dist_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict[str, Any]:
    """CPU, cores, load and versions of what the runtime stands on (torch added by callers)."""
    import onnxruntime

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": affinity,
        "load_average": list(os.getloadavg()),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "versions": {
            "numpy": np.__version__,
            "onnxruntime": onnxruntime.__version__,
            "eclipse-zenoh": _dist_version("eclipse-zenoh"),
        },
    }

"""Latency of one call, as percentiles over many calls (shared by the CLI and the benchmark)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def time_calls(fn: Callable[[], object], *, runs: int = 200, warmup: int = 20) -> dict[str, float]:
    """p50/p99/mean in milliseconds of ``fn()``; warm-up calls first (allocations, caches)."""
    for _ in range(warmup):
        fn()
    samples = np.empty(runs)
    for k in range(runs):
        start = time.perf_counter()
        fn()
        samples[k] = time.perf_counter() - start
    ms = samples * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "runs": runs,
    }


def runs_for(budget_s: float, one_call_s: float, lo: int = 20, hi: int = 500) -> int:
    """How many timed calls fit a time budget, clamped: slow models get fewer, not none."""
    return int(min(hi, max(lo, budget_s / max(one_call_s, 1e-6))))

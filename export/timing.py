"""The one call timer: calls interleaved in rounds, percentiles, the ratio of two medians.

Every latency figure of the project that compares calls goes through :func:`interleaved`: the
export pipeline (fp32 against int8, through :func:`time_calls`), ``pew-nav bench``'s model table
(onnxruntime against torch eager, ``benchmarks.bench_models``) and ``benchmarks/bench_export.py``.
Rounds give every candidate its share of calls in turn, so load from other processes on a
shared machine hits every candidate alike; percentiles are over all rounds.

It lives in ``export`` rather than in the ``benchmarks`` package because the export pipeline
uses it and ``benchmarks`` sits above ``export``; it needs numpy only, so the torch-free
end-to-end benchmark takes :func:`percentiles` from here too.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Mapping, Sequence

import numpy as np


def interleaved(
    fns: Mapping[Hashable, Callable[[], object]],
    *,
    rounds: int = 5,
    budget_s: float = 2.0,
    calls: int | None = None,
    warmup: int = 3,
    min_calls: int = 5,
    max_calls: int = 2000,
    progress: Callable[[int, int], None] | None = None,
) -> dict[Hashable, np.ndarray]:
    """Seconds per call of each ``fns`` value, timed in ``rounds`` interleaved rounds.

    Each function first gets ``warmup`` untimed calls (allocations, caches) and, unless
    ``calls`` is given, one timed call that estimates its cost. A round then gives each, in
    turn, ``calls`` timed calls or as many as fit ``budget_s / rounds`` (clamped to
    ``[min_calls, max_calls]``: slow functions get fewer, never none). ``progress(done, total)``
    is called after each function's share of a round.
    """
    per_call: dict[Hashable, int] = {}
    for key, fn in fns.items():
        for _ in range(warmup):
            fn()
        if calls is None:
            t = time.perf_counter()
            fn()
            one_call_s = time.perf_counter() - t
            per_call[key] = runs_for(budget_s / rounds, one_call_s, min_calls, max_calls)
        else:
            per_call[key] = calls
    samples: dict[Hashable, list[float]] = {key: [] for key in fns}
    total, done = rounds * len(fns), 0
    for _ in range(rounds):
        for key, fn in fns.items():
            out = samples[key]
            for _ in range(per_call[key]):
                t = time.perf_counter()
                fn()
                out.append(time.perf_counter() - t)
            done += 1
            if progress:
                progress(done, total)
    return {key: np.asarray(v) for key, v in samples.items()}


def runs_for(budget_s: float, one_call_s: float, lo: int = 20, hi: int = 500) -> int:
    """How many timed calls fit a time budget, clamped: slow models get fewer, not none."""
    return int(min(hi, max(lo, budget_s / max(one_call_s, 1e-6))))


def percentiles(values_us: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """p50 / p99 / max in the samples' unit (microseconds by the keys' names) and n."""
    if len(values_us) == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None, "n": 0}
    a = np.asarray(values_us, dtype=np.float64)
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
        "n": len(a),
    }


def ratio(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float:
    """Median of ``a`` over median of ``b`` (how many times slower ``a`` is)."""
    return float(np.percentile(a, 50) / np.percentile(b, 50))


def time_calls(fn: Callable[[], object], *, runs: int = 200, warmup: int = 20) -> dict[str, float]:
    """p50/p99/mean in milliseconds of ``runs`` calls of ``fn()`` after ``warmup`` calls."""
    ms = interleaved({"fn": fn}, rounds=1, calls=runs, warmup=warmup)["fn"] * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "runs": runs,
    }

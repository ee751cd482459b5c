"""``export.timing``: the one call timer (interleaved rounds, call budgets, percentiles, ratio)
that the export pipeline and every benchmark share."""

from __future__ import annotations

import time

import numpy as np
import pytest

from export.timing import interleaved, percentiles, ratio, time_calls


def test_rounds_interleave_the_candidates_after_their_warm_up() -> None:
    calls: list[str] = []
    fns = {name: (lambda name=name: calls.append(name)) for name in ("a", "b")}
    samples = interleaved(fns, rounds=2, calls=3, warmup=1)
    # Warm-up of each, then each round gives a and b their three calls in turn.
    assert calls == ["a", "b", *"aaabbb", *"aaabbb"]
    assert {k: len(v) for k, v in samples.items()} == {"a": 6, "b": 6}
    assert all(np.all(v >= 0) for v in samples.values())


def test_the_budget_sets_the_calls_clamped_to_the_bounds() -> None:
    def slow() -> None:
        time.sleep(0.01)  # real time: what the budget is spent on

    got = interleaved({"slow": slow, "fast": lambda: None}, rounds=2, budget_s=0.04, warmup=0,
                      min_calls=3, max_calls=50)  # fmt: skip
    assert len(got["slow"]) == 2 * 3  # ~2 calls fit 0.02 s a round: raised to min_calls
    assert len(got["fast"]) == 2 * 50  # thousands fit: capped at max_calls
    assert float(np.median(got["slow"])) >= 0.01


def test_progress_counts_every_share_of_every_round() -> None:
    seen: list[tuple[int, int]] = []
    interleaved({"a": lambda: None, "b": lambda: None}, rounds=3, calls=1, warmup=0,
                progress=lambda done, total: seen.append((done, total)))  # fmt: skip
    assert seen == [(k, 6) for k in range(1, 7)]


def test_percentiles_and_ratio() -> None:
    assert percentiles([]) == {"p50_us": None, "p99_us": None, "max_us": None, "n": 0}
    p = percentiles(list(range(1, 101)))
    assert p["p50_us"] == pytest.approx(50.5) and p["max_us"] == 100 and p["n"] == 100
    assert p["p50_us"] <= p["p99_us"] <= p["max_us"]
    assert ratio([2.0, 4.0, 6.0], [1.0, 2.0, 3.0]) == pytest.approx(2.0)


def test_time_calls_reports_milliseconds_of_the_asked_runs() -> None:
    n = [0]

    def fn() -> None:
        n[0] += 1

    out = time_calls(fn, runs=25, warmup=5)
    assert n[0] == 30 and out["runs"] == 25
    assert 0 <= out["p50_ms"] <= out["p99_ms"] and out["mean_ms"] >= 0

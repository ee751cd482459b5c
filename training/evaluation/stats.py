"""Paired comparisons between methods on the same episodes, and the spread across training seeds.

Every method runs the same episodes (``training.envs.episodes``), so two methods are compared on
the episodes where exactly one of them arrives: the exact McNemar test, a two-sided binomial
test of those discordant episodes against 1/2. It is exact at any n (no chi-square
approximation) and needs no assumption beyond the pairing.
"""

from __future__ import annotations

import itertools
import math
import statistics
from typing import Any


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Two-sided exact McNemar p-value for ``a_only`` / ``b_only`` discordant pairs."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    # P(X <= k) for X ~ Binomial(n, 1/2), doubled; summed in log space so n in the thousands
    # neither overflows nor underflows.
    logs = [
        math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2)
        for i in range(k + 1)
    ]
    top = max(logs)
    tail = math.exp(top) * sum(math.exp(v - top) for v in logs)
    return min(1.0, 2.0 * tail)


def _key(ep: dict[str, Any]) -> tuple[str, int, tuple[float, ...]]:
    return (ep["world"], ep.get("index", -1), tuple(ep["start"]) + tuple(ep["goal"]))


def pair(rows_a: list[dict], rows_b: list[dict]) -> tuple[int, int, int]:
    """(n paired episodes, a-only successes, b-only successes) over the rows' episodes."""
    a = {_key(e): e["outcome"] == "arrived" for r in rows_a for e in r["episodes"]}
    b = {_key(e): e["outcome"] == "arrived" for r in rows_b for e in r["episodes"]}
    common = a.keys() & b.keys()
    a_only = sum(1 for k in common if a[k] and not b[k])
    b_only = sum(1 for k in common if b[k] and not a[k])
    return len(common), a_only, b_only


def primary_rows(results: list[dict]) -> list[dict]:
    """One row per method and cell: the first training seed's where there are several."""
    return [r for r in results if r.get("model_seed", 0) == 0 and "episodes" in r]


def comparisons(results: list[dict], alpha: float = 0.05) -> list[dict[str, Any]]:
    """Every pair of methods, per world entry and bin and pooled per bin (``world: "all"``)."""
    rows = primary_rows(results)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    worlds = list(dict.fromkeys(r["world"] for r in rows))
    bins = list(dict.fromkeys(r["bin"] for r in rows))
    out = []
    for a, b in itertools.combinations(methods, 2):
        for band in bins:
            for world in [*worlds, "all"]:
                pick = [r for r in rows if r["bin"] == band and world in ("all", r["world"])]
                ra = [r for r in pick if r["method"] == a]
                rb = [r for r in pick if r["method"] == b]
                if not ra or not rb:
                    continue
                n, a_only, b_only = pair(ra, rb)
                p = mcnemar_exact(a_only, b_only)
                out.append(
                    {
                        "a": a,
                        "b": b,
                        "world": world,
                        "bin": band,
                        "n": n,
                        "a_only": a_only,
                        "b_only": b_only,
                        "p_value": p,
                        "significant": p < alpha,
                    }
                )
    return out


def seed_spread(results: list[dict]) -> list[dict[str, Any]]:
    """Per method with several training seeds, per cell: per-seed success, mean and sd."""
    seeded = [r for r in results if "model_seed" in r]
    out = []
    cells = dict.fromkeys((r["method"], r["world"], r["bin"]) for r in seeded)
    for method, world, band in cells:
        rates = [
            r["success_rate"]
            for r in sorted(seeded, key=lambda r: r["model_seed"])
            if (r["method"], r["world"], r["bin"]) == (method, world, band)
        ]
        out.append(
            {
                "method": method,
                "world": world,
                "bin": band,
                "seeds": len(rates),
                "success_per_seed": rates,
                "success_mean": statistics.fmean(rates),
                "success_sd": statistics.stdev(rates) if len(rates) > 1 else 0.0,
            }
        )
    return out

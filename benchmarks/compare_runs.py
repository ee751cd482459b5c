"""Compare methods from different evaluation reports on the same episodes, paired.

``pew-nav eval --merge`` joins reports of *different* methods; this compares runs that share a
method name (the same method trained two ways, e.g. on fixed worlds and on the stream), as long
as the reports were made on the same episode set (same worlds, bins, episodes and seed: the
episode keys must match, and the pairing counts only episodes present in both).

Prints a markdown table per bin (success, timeout and collision rates, mean decisions and turn
reversals of each run) and the exact McNemar test for every pair of runs, per bin and pooled.

Run: ``python benchmarks/compare_runs.py oracle=A.json:hl-oracle lidar=A.json:hl-lidar
shipped=B.json:pew-hrl``
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from training.evaluation.stats import mcnemar_exact, pair, primary_rows


def _rows(spec: str) -> tuple[str, list[dict]]:
    label, _, rest = spec.partition("=")
    path, _, method = rest.rpartition(":")
    if not label or not path or not method:
        raise SystemExit(f"expected LABEL=FILE:METHOD, got {spec!r}")
    report = json.loads(Path(path).read_text())
    rows = [r for r in primary_rows(report["results"]) if r["method"] == method]
    if not rows:
        raise SystemExit(f"{path} has no results for {method!r}")
    return label, rows


def _rate(rows: list[dict], outcome: str) -> float:
    eps = [e for r in rows for e in r["episodes"]]
    return sum(e["outcome"] == outcome for e in eps) / max(1, len(eps))


def _mean(rows: list[dict], key: str) -> float:
    vals = [e[key] for r in rows for e in r["episodes"] if e.get(key) is not None]
    return sum(vals) / len(vals) if vals else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="LABEL=REPORT.json:METHOD")
    args = p.parse_args(argv)
    runs = dict(_rows(s) for s in args.runs)
    bins = list(dict.fromkeys(r["bin"] for rows in runs.values() for r in rows))
    print("| run | bin | n | success | timeout | collision | decisions | turn reversals |")
    print("|---|---|---|---|---|---|---|---|")
    for band in [*bins, "all"]:
        for label, rows in runs.items():
            pick = [r for r in rows if band in ("all", r["bin"])]
            n = sum(len(r["episodes"]) for r in pick)
            print(
                f"| {label} | {band} | {n} | {_rate(pick, 'arrived'):.2f} | "
                f"{_rate(pick, 'timeout'):.2f} | {_rate(pick, 'collision'):.2f} | "
                f"{_mean(pick, 'decisions'):.1f} | {_mean(pick, 'turn_reversals'):.1f} |"
            )
    print()
    print("| a | b | bin | paired n | a only | b only | McNemar p |")
    print("|---|---|---|---|---|---|---|")
    for a, b in itertools.combinations(runs, 2):
        for band in [*bins, "all"]:
            ra = [r for r in runs[a] if band in ("all", r["bin"])]
            rb = [r for r in runs[b] if band in ("all", r["bin"])]
            n, a_only, b_only = pair(ra, rb)
            p_value = mcnemar_exact(a_only, b_only)
            print(f"| {a} | {b} | {band} | {n} | {a_only} | {b_only} | {p_value:.2g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

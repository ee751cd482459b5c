"""Tune the DWA baseline on the val worlds only, and print every candidate's figures.

    python benchmarks/tune_dwa.py [--episodes 24] [--json runs/dwa_tune.json]

Each candidate changes a few DWAConfig fields from the defaults; all run the same val episodes
(the val suite pooled, every bin), so the comparison is paired. The winner is the highest mean
success over the bins (ties: higher SPL); copy it into ``configs/dwa.toml`` and the defaults of
``pew_runtime.contract.dwa.DWAConfig``. The test worlds are never touched here.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.evaluation.evaluate import EvalConfig, evaluate

CANDIDATES: dict[str, dict] = {
    "defaults": {},
    "more-speed": {"speed": 0.5, "heading": 0.6},
    "more-heading": {"heading": 1.5, "progress": 0.5},
    "more-clearance": {"clearance": 1.0, "clearance_cap": 0.5},
    "long-horizon": {"horizon_s": 2.4},
    "wide-margin": {"margin": 0.08},
    "progress-only": {"heading": 0.2, "progress": 2.0},
    # second round, around the two best of the first (progress-only 0.389, more-speed 0.347)
    "progress+speed": {"heading": 0.2, "progress": 2.0, "speed": 0.5},
    "no-heading+speed": {"heading": 0.0, "progress": 2.0, "speed": 0.5},
    "progress-3": {"heading": 0.2, "progress": 3.0, "speed": 0.3},
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=24, help="episodes per bin (val pooled)")
    p.add_argument("--json", type=Path, help="write every candidate's rows here")
    p.add_argument("--only", help="comma-separated candidate names (default: all)")
    args = p.parse_args()
    names = args.only.split(",") if args.only else list(CANDIDATES)
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        p.error(f"unknown candidate(s) {', '.join(unknown)}; known: {', '.join(CANDIDATES)}")
    table = {}
    for name in names:
        params = CANDIDATES[name]
        t0 = time.perf_counter()
        cfg = EvalConfig(methods=("dwa",), worlds=("val",), episodes=args.episodes, dwa=params)
        report, _ = evaluate(cfg, DEFAULT_SPEC, progress=False)
        rows = report["results"]
        table[name] = {
            "params": params,
            "success": float(np.mean([r["success_rate"] for r in rows])),
            "spl": float(np.mean([r["spl"] for r in rows])),
            "collision": float(np.mean([r["collision_rate"] for r in rows])),
            "per_bin": {r["bin"]: r["success_rate"] for r in rows},
        }
        t = table[name]
        print(
            f"{name:15} success {t['success']:.3f}  SPL {t['spl']:.3f}  collision "
            f"{t['collision']:.3f}  per bin {t['per_bin']}  ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    best = max(table, key=lambda k: (table[k]["success"], table[k]["spl"]))
    print(f"best on val of these: {best} {CANDIDATES[best]}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"candidates": table, "best": best}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

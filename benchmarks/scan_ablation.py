"""Which part of a scanned map costs the policies: the turn, the ragged edges or the clutter?

Runs the ``val-scan`` suite's homes five ways -- as plans, turned only, ragged only, cluttered
only, and fully scanned (the suite itself) -- for the LL alone (``ll-eval``: subgoals, chained
as under an HL) and for HL methods (``pew-nav eval`` in-process), and prints success,
collision and timeout rates per variant. The variants swap the world loader of evaluation for
the run (the suite's names and seeds stay, so each variant keeps its episode keying); every
figure comes from the project's own evaluation code.

Run: ``python benchmarks/scan_ablation.py [--ll models/ll.pt] [--methods pew-hrl]
[--models models] [--ll-episodes 2000] [--episodes 100]``
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from unittest import mock

from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.generate import generate_world
from sim_bridge.worlds.scanned_map import ScanStyle, scanned_world
from sim_bridge.worlds.splits import NAMED_WORLDS

VARIANTS: dict[str, ScanStyle | None] = {
    "plan": None,
    "turn only": ScanStyle(edge_noise=0.0, clutter_per_m2=0.0),
    "ragged only": ScanStyle(turn_deg=(0.0, 0.0), clutter_per_m2=0.0),
    "clutter only": ScanStyle(turn_deg=(0.0, 0.0), edge_noise=0.0),
    "scanned (val-scan)": ScanStyle(),
}


def loader(style: ScanStyle | None, fallback: Callable[[str], World]) -> Callable[[str], World]:
    """``load_world`` with the scan suites' homes built in ``style`` (None: the plan)."""

    def load(name: str) -> World:
        spec = NAMED_WORLDS.get(name)
        if spec is None or spec.style != "scan":
            return fallback(name)
        plan = generate_world(spec.seed, target_area=spec.area_m2, rooms=spec.rooms, name=name)
        return plan if style is None else scanned_world(plan, spec.seed, name=name, style=style)

    return load


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ll", type=Path, default=Path("models/ll.pt"))
    p.add_argument("--ll-episodes", type=int, default=2000, help="0 skips the LL")
    p.add_argument("--methods", default="pew-hrl", help="HL methods; empty skips them")
    p.add_argument("--models", default="models")
    p.add_argument("--episodes", type=int, default=100, help="per bin")
    p.add_argument("--variants", default=",".join(VARIANTS))
    args = p.parse_args(argv)
    import training.envs.episodes as episodes
    import training.evaluation.ll_eval as ll_eval
    from training.evaluation.evaluate import EvalConfig, evaluate

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    methods = tuple(m for m in args.methods.split(",") if m)
    print("variant              level      success  collisions  timeouts  n")
    for name in variants:
        style = VARIANTS[name]
        if args.ll_episodes > 0:
            with mock.patch.object(ll_eval, "load_world", loader(style, ll_eval.load_world)):
                r = ll_eval.evaluate_ll(
                    args.ll, ("val-scan",), args.ll_episodes, seed=1, chain=1.0, progress=False
                )
            print(
                f"{name:20s} {'LL':10s} {r['success_rate']:7.3f}  {r['collision_rate']:10.3f}  "
                f"{r['timeout_rate']:8.3f}  {r['episodes']}",
                flush=True,
            )
        if methods:
            cfg = EvalConfig(
                methods=methods, worlds=("val-scan",), episodes=args.episodes, models=args.models
            )
            with mock.patch.object(episodes, "load_world", loader(style, episodes.load_world)):
                report, _ = evaluate(cfg, progress=False)
            for m in methods:
                eps = [e for r in report["results"] if r["method"] == m for e in r["episodes"]]
                rate = {k: sum(e["outcome"] == k for e in eps) / len(eps) for k in
                        ("arrived", "collision", "timeout")}  # fmt: skip
                print(
                    f"{name:20s} {m:10s} {rate['arrived']:7.3f}  {rate['collision']:10.3f}  "
                    f"{rate['timeout']:8.3f}  {len(eps)}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

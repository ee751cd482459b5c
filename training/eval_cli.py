"""``pew-nav eval``: the paper's Tables I and II on held-out worlds, for any trained methods."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from training.evaluate import CHECKPOINTS, EvalConfig, evaluate, parse_bins


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pew-nav eval", description=__doc__)
    p.add_argument(
        "--methods",
        default="pew-hrl,ddpg-flat,ddqn-discrete",
        help=f"comma-separated, from: {', '.join(CHECKPOINTS)}",
    )
    p.add_argument(
        "--worlds",
        default="test-a,test-b,test-c",
        help="comma-separated world names or integer seeds (e.g. test-a,123456)",
    )
    p.add_argument("--bins", default="2-5,5-8,8-10", help="start-goal distance bins in metres")
    p.add_argument("--episodes", type=int, default=100, help="episodes per method x world x bin")
    p.add_argument("--seed", type=int, default=0, help="seeds the episode set")
    p.add_argument("--models", default="models", help="directory with the trained checkpoints")
    p.add_argument("--episode-time", type=float, default=120.0, help="limit in simulated seconds")
    p.add_argument("--json", type=Path, help="write the results JSON here")
    p.add_argument("--md", type=Path, help="write the markdown tables here")
    p.add_argument("--png", type=Path, help="write the grouped bar chart here")
    p.add_argument("--trajectories", type=Path, help="draw episodes on the world maps here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        methods = tuple(m for m in args.methods.split(",") if m)
        unknown = [m for m in methods if m not in CHECKPOINTS]
        if unknown:
            raise ValueError(
                f"unknown method(s) {', '.join(unknown)}; known: {', '.join(CHECKPOINTS)}"
            )
        if args.episodes <= 0:
            raise ValueError("--episodes must be positive")
        cfg = EvalConfig(
            methods=methods,
            worlds=tuple(w for w in args.worlds.split(",") if w),
            bins=parse_bins(args.bins),
            episodes=args.episodes,
            seed=args.seed,
            models=args.models,
            episode_time_s=args.episode_time,
        )
        report, raw = evaluate(cfg)
    except (ValueError, FileNotFoundError) as exc:
        print(f"pew-nav eval: {exc}", file=sys.stderr)
        return 2
    from training.eval_report import bar_chart, draw_trajectories, markdown_tables, write_json

    tables = markdown_tables(report)
    print(tables)
    if args.json:
        write_json(report, args.json)
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(tables)
    if args.png:
        bar_chart(report, args.png)
    if args.trajectories:
        draw_trajectories(report, raw, args.trajectories)
    return 0

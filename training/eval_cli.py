"""``pew-nav eval``: the paper's Tables I and II on held-out worlds, for any trained methods.

In-process by default (torch policies on the grid backend). ``--through-runtime`` drives the
same episodes through the deployed stack instead (sim bridge + ONNX runtime as processes over
loopback zenoh, see ``training.evaluation.through_runtime``); ``--compare`` runs both and reports
how many
episodes end the same way.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pew_runtime.cli.args import Parser, guard
from sim_bridge.grid.actuation import ACTUATIONS
from training.cli_util import add_ray_option
from training.evaluation.evaluate import (
    CHECKPOINTS,
    LL_LOOPS,
    SHIELD_SUFFIX,
    SHIELDABLE,
    EvalConfig,
    evaluate,
    is_known_method,
    parse_bins,
)
from training.evaluation.report import DRAW_PICKS
from training.evaluation.through_runtime import CAMERA, DECISIONS, PHYSICS, RUNTIME_METHODS

PROG = "pew-nav eval"


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description=__doc__)
    p.add_argument(
        "--methods",
        default="pew-hrl,ddpg-flat,ddqn-discrete",
        help=f"comma-separated, from: {', '.join(CHECKPOINTS)}",
    )
    p.add_argument(
        "--worlds",
        default="test-a,test-b,test-c",
        help="comma-separated world entries: named worlds (test-a, val-03, procgen-test-12), "
        "suites pooled into one entry (val, procgen-test), the group 'test' (= test-a,test-b,"
        "test-c,procgen-test), integer seeds (123456) or ROS map .yaml paths; 'pew-nav world "
        "list' shows the splits. Select and tune on val; report on test",
    )
    p.add_argument("--bins", default="2-5,5-8,8-10", help="start-goal distance bins in metres")
    p.add_argument("--episodes", type=int, default=100, help="episodes per method x world x bin")
    p.add_argument("--seed", type=int, default=0, help="seeds the episode set")
    p.add_argument("--models", default="models", help="directory with the trained checkpoints")
    p.add_argument(
        "--models-seeds",
        action="append",
        default=[],
        metavar="METHOD=DIR0,DIR1,...",
        help="several training seeds of one method (repeatable): each directory holds that "
        "seed's checkpoints; the report gives per-seed rows, mean and spread, and compares "
        "methods on the first seed's episodes",
    )
    p.add_argument(
        "--dwa-config",
        type=Path,
        help="TOML file of DWA parameters (the [dwa] table of configs/dwa.toml); "
        "default: pew_runtime.contract.dwa.DWAConfig's (tuned on val)",
    )
    p.add_argument("--episode-time", type=float, default=120.0, help="limit in simulated seconds")
    p.add_argument(
        "--no-turn-back",
        action="store_true",
        help="HL methods: no rotation right after one the other way "
        "(navigation.turn_back_mask; a policy trained with it gets it unasked; not with --ray)",
    )
    p.add_argument(
        "--visit-memory",
        type=float,
        default=0.0,
        metavar="W",
        help="HL methods, in-process: lower each grid subgoal's Q by W x the Q spread for the "
        "places the robot has been (navigation.visit_penalised; 0 = the paper's memoryless HL)",
    )
    p.add_argument(
        "--collision-margin",
        type=float,
        default=0.0,
        metavar="M",
        help="in-process: count a collision already M metres from an occupied cell (default 0, "
        "the training env's overlap test; pybullet's robot touches boxes at 0-1 cm)",
    )
    p.add_argument(
        "--actuation",
        choices=tuple(ACTUATIONS),
        default="ideal",
        help="in-process: ideal (the command is the motion, as in training; default) or robot "
        "(acceleration limits, wheel gains and command delay drawn per episode from "
        "sim_bridge.grid.actuation.ROBOT_RANGES)",
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="pass the LL's (in-process also ddpg-flat's) wheel commands through DWA's "
        "admissibility check against the scan (pew_runtime.contract.dwa, parameters from "
        "--dwa-config; "
        "through the runtime: navigation.shield = true)",
    )
    p.add_argument(
        "--ll-loop",
        choices=LL_LOOPS,
        default="python",
        help="in-process, HL methods: python (the numpy LL and the env's tick loop; default) or "
        "compiled (the LL and every tick of a decision in one numba call, as training runs it; "
        "LL actions differ by float32 rounding; not with --shield)",
    )
    p.add_argument("--json", type=Path, help="write the results JSON here")
    p.add_argument("--md", type=Path, help="write the markdown tables here")
    p.add_argument("--png", type=Path, help="write the grouped bar chart here")
    p.add_argument("--trajectories", type=Path, help="draw episodes on the world maps here")
    p.add_argument(
        "--draw",
        choices=DRAW_PICKS,
        default="first",
        help="with --trajectories: each cell's first episodes, the first ones some method "
        "failed (collision or timeout), or the timeouts that revisited places most",
    )
    p.add_argument(
        "--draw-count", type=int, default=2, help="with --trajectories: episodes drawn per cell"
    )
    p.add_argument(
        "--through-runtime",
        action="store_true",
        help="drive the episodes through 'pew-nav sim --lockstep' + 'pew-nav run --sim-time' "
        f"(methods: {', '.join(RUNTIME_METHODS)})",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="with --through-runtime: also run in-process and report per-episode agreement",
    )
    p.add_argument(
        "--physics",
        choices=PHYSICS,
        default="kinematic",
        help="with --through-runtime: the bridge's physics (kinematic = the env's; default)",
    )
    p.add_argument(
        "--decisions",
        choices=DECISIONS,
        default="subgoal-end",
        help="with --through-runtime: the runtime's navigation.decisions (subgoal-end: as "
        "the env decides, and the runtime's default)",
    )
    p.add_argument(
        "--camera",
        choices=CAMERA,
        default="every-step",
        help="with --through-runtime: the bridge renders every step (every-step: PEW sees the "
        "decision pose, as the env) or at the spec's camera rate (spec: images up to one "
        "camera period old, as on a robot)",
    )
    add_ray_option(p)
    p.add_argument(
        "--workers", type=int, help="with --ray: cells evaluated at once (default: all CPUs)"
    )
    p.add_argument(
        "--merge",
        help="comma-separated result JSONs of runs on the same episode set (e.g. methods run in "
        "parallel processes): write them as one report to --json/--md/--png, evaluating nothing",
    )
    return p


def _merge(args: argparse.Namespace) -> int:
    import json

    from training.evaluation.report import merge_reports

    try:
        paths = [Path(p) for p in args.merge.split(",") if p]
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise FileNotFoundError(f"no result file(s) {', '.join(missing)}")
        try:
            reports = [json.loads(p.read_text()) for p in paths]
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"not a result JSON: {exc}") from exc
        report = merge_reports(reports)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        print(f"pew-nav eval --merge: {exc}", file=sys.stderr)
        return 2
    _write_outputs(report, args)
    return 0


def _model_seeds(items: list[str], methods: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        method, sep, dirs = item.partition("=")
        if not sep or not dirs:
            raise ValueError(f"--models-seeds {item!r}: expected METHOD=DIR0,DIR1,...")
        if method not in methods:
            raise ValueError(f"--models-seeds {method!r} is not among --methods")
        if method == "dwa":
            raise ValueError("--models-seeds: dwa has no trained models")
        paths = tuple(d for d in dirs.split(",") if d)
        missing = [d for d in paths if not Path(d).is_dir()]
        if missing:
            raise FileNotFoundError(f"--models-seeds: no directory {', '.join(missing)}")
        out[method] = paths
    return out


def _dwa_params(path: Path | None) -> dict:
    if path is None:
        return {}
    import tomllib

    from pew_runtime.contract.dwa import DWAConfig

    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FileNotFoundError(f"--dwa-config {path}: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--dwa-config {path}: not TOML ({exc})") from None
    params = data.get("dwa", data)  # a runtime config's [dwa] table, or a bare table
    DWAConfig.from_dict(params)  # refuses unknown keys and bad values here, before any run
    return params


def _write_outputs(report: dict, args: argparse.Namespace) -> None:
    """Print the tables; write the JSON, markdown and bar chart that were asked for."""
    from training.evaluation.report import bar_chart, finalize, markdown_tables, write_json

    finalize(report)
    tables = markdown_tables(report)
    print(tables)
    if args.json:
        write_json(report, args.json)
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(tables)
    if args.png:
        bar_chart(report, args.png)


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.merge:
        return _merge(args)
    try:
        methods = tuple(m for m in args.methods.split(",") if m)
        unknown = [m for m in methods if not is_known_method(m)]
        if unknown:
            raise ValueError(
                f"unknown method(s) {', '.join(unknown)}; known: {', '.join(CHECKPOINTS)}, "
                f"and {', '.join(m + SHIELD_SUFFIX for m in SHIELDABLE)} (with the safety layer)"
            )
        if args.episodes <= 0:
            raise ValueError("--episodes must be positive")
        if args.draw_count <= 0:
            raise ValueError("--draw-count must be positive")
        runtime_only = [
            flag
            for flag, given in (
                ("--compare", args.compare),
                ("--physics", args.physics != "kinematic"),
                ("--decisions", args.decisions != "subgoal-end"),
                ("--camera", args.camera != "every-step"),
            )
            if given
        ]
        if args.ray is not None and args.through_runtime:
            raise ValueError("--ray evaluates in-process episodes; drop --through-runtime")
        if args.workers is not None and args.ray is None:
            raise ValueError("--workers only applies with --ray")
        if runtime_only and not args.through_runtime:
            raise ValueError(f"{', '.join(runtime_only)} only apply with --through-runtime")
        if args.through_runtime:
            from training.evaluation.through_runtime import check_methods

            check_methods(methods)
        worlds = tuple(w for w in args.worlds.split(",") if w)
        if not worlds:
            raise ValueError("--worlds names no world")
        cfg = EvalConfig(
            methods=methods,
            worlds=worlds,
            bins=parse_bins(args.bins),
            episodes=args.episodes,
            seed=args.seed,
            models=args.models,
            episode_time_s=args.episode_time,
            model_seeds=_model_seeds(args.models_seeds, methods),
            dwa=_dwa_params(args.dwa_config),
            no_turn_back=args.no_turn_back,
            visit_memory=args.visit_memory,
            collision_margin_m=args.collision_margin,
            actuation=args.actuation,
            shield=args.shield,
            ll_loop=args.ll_loop,
        )
        if args.through_runtime and args.ll_loop != "python":
            raise ValueError("--ll-loop applies in-process, not with --through-runtime")
        if args.shield and args.ray is not None:
            raise ValueError("--shield does not run with --ray")
        if args.no_turn_back and args.ray is not None:
            raise ValueError("--no-turn-back does not run with --ray")
        if args.visit_memory and (args.ray is not None or args.through_runtime):
            raise ValueError(
                "--visit-memory runs in-process only (not with --ray or through the runtime)"
            )
        if args.through_runtime:
            report, raw = _through_runtime(cfg, args)
        elif args.ray is not None:
            from training.cluster.eval import evaluate_on_ray

            report, raw = evaluate_on_ray(cfg, address=args.ray, workers=args.workers or 0)
        else:
            report, raw = evaluate(cfg)
    except (ValueError, FileNotFoundError) as exc:
        print(f"pew-nav eval: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # the bridge or runtime failed
        print(f"pew-nav eval: {exc}", file=sys.stderr)
        return 1
    _write_outputs(report, args)
    if "agreement" in report:
        from training.evaluation.through_runtime import agreement_lines

        for line in agreement_lines(report["agreement"]):
            print(line)
    for method, t in report.get("timing", {}).items():
        print(
            f"through the runtime, {method}: {t['mean_wall_s']:.2f} s wall per episode, "
            f"{t['sim_s_per_wall_s']:.1f}x real time"
        )
    for method, counts in report.get("counters", {}).items():
        print(f"counters {method}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if args.trajectories:
        from training.evaluation.report import draw_trajectories

        draw_trajectories(report, raw, args.trajectories, args.draw_count, args.draw)
    return 0


def _through_runtime(cfg: EvalConfig, args: argparse.Namespace) -> tuple[dict, dict]:
    from training.evaluation.through_runtime import (
        RuntimeEvalOptions,
        agreement,
        evaluate_through_runtime,
    )

    opts = RuntimeEvalOptions(physics=args.physics, decisions=args.decisions, camera=args.camera)
    report, raw = evaluate_through_runtime(cfg, opts)
    if args.compare:
        in_report, in_raw = evaluate(cfg)
        report["in_process"] = in_report["results"]
        report["agreement"] = agreement(cfg, in_raw, raw)
    return report, raw

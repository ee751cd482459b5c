"""``pew-nav train ...``: data generation, training and evaluation of the learned parts.

``pew-nav train pipeline`` runs every stage in order, then the export and a validation
evaluation (``pew-nav train pipeline --help``; it lives in export.train_pipeline)."""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from pathlib import Path

from pew_runtime.cli.args import Parser, guard
from training.cli_util import (
    add_collect_options,
    add_dataclass_options,
    add_ray_option,
    build_config,
    collection,
    preset_help,
)

PROG = "pew-nav train"


def _parser() -> argparse.ArgumentParser:
    from training.pew.data import PewDataConfig
    from training.pew.train import PRESETS, PewTrainConfig

    parser = Parser(
        prog=PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="what", required=True, metavar="WHAT", parser_class=Parser)

    data = sub.add_parser("pew-data", help="generate the PEW data set (resumable)")
    from training.pew.data import DATA_PRESETS

    data.add_argument(
        "--preset", choices=sorted(DATA_PRESETS), default="default", help=preset_help(DATA_PRESETS)
    )
    add_dataclass_options(data, PewDataConfig)
    data.add_argument(
        "--workers",
        type=int,
        help="processes making shards (default 1); with --ray, tasks in flight (default: all CPUs)",
    )
    add_ray_option(data)

    pew = sub.add_parser("pew", help="train the PEW model (resumable)")
    pew.add_argument(
        "--preset", choices=sorted(PRESETS), default="default", help=preset_help(PRESETS)
    )
    add_dataclass_options(pew, PewTrainConfig)

    ll = sub.add_parser("ll", help="train the low-level DDPG policy (resumable)")
    from sim_bridge.grid.actuation import ACTUATIONS
    from training.presets import FLAT_PRESETS, HL_PRESETS, LL_PRESETS, typed_preset_help

    ll.add_argument(
        "--preset",
        choices=sorted(LL_PRESETS),
        default="default",
        help=typed_preset_help(LL_PRESETS),
    )
    ll.add_argument("--out", help="run directory (default runs/ll)")
    ll.add_argument("--seed", type=int, help="random seed (default 0)")
    add_collect_options(ll)

    from training.methods import HL_METHODS, METHODS

    for method in METHODS:
        m = sub.add_parser(method, help=f"train {method} (resumable)")
        presets = HL_PRESETS if method in HL_METHODS else FLAT_PRESETS
        m.add_argument(
            "--preset",
            choices=sorted(presets),
            default="default",
            help=typed_preset_help(presets),
        )
        m.add_argument("--out", help=f"run directory (default runs/{method})")
        m.add_argument("--seed", type=int, default=0, help="random seed of the run (default 0)")
        add_collect_options(m)
        if method not in HL_METHODS:
            m.add_argument(
                "--reward",
                type=_reward_arg,
                metavar="KEY=VALUE,...",
                help="override the preset's reward: arrive= (eq. 7's arrival reward, default "
                "20), collision= (default -3), progress= (per metre toward the target, default "
                "10), step= (added to each step that neither arrives nor collides, default 0; "
                "not in eq. 7); e.g. collision=-20 (recorded in the checkpoint)",
            )
        if method in HL_METHODS:
            m.add_argument("--ll", type=Path, default=Path("models/ll.pt"), help="LL checkpoint")
            m.add_argument(
                "--pew",
                type=Path,
                default=Path("models/pew_lite.pt"),
                help="PEW checkpoint (pew-hrl, hl-lidar-rgb)",
            )
            m.add_argument(
                "--pew-source",
                choices=["model", "labels"],
                default="model",
                help="PEW values from the model (paper) or ground truth (faster)",
            )
            m.add_argument(
                "--no-turn-back",
                action="store_true",
                help="no rotation right after one the other way, while acting and in the TD "
                "target (not in the paper; recorded in the checkpoint, applied at evaluation)",
            )
            m.add_argument(
                "--double-dqn",
                action="store_true",
                help="Double DQN targets (van Hasselt et al.; not in the paper's HL)",
            )
            m.add_argument(
                "--shield",
                action="store_true",
                help="train over the LL with the safety layer, as pew-nav run drives it by "
                "default (navigation.shield; not in the paper; recorded in the checkpoint)",
            )
            m.add_argument(
                "--init",
                type=Path,
                metavar="CHECKPOINT",
                help="start from this checkpoint's Q-network (fine-tuning; the *finetune "
                "presets need it; read only when the run directory has no checkpoint yet)",
            )

    pub = sub.add_parser("publish", help="ship a checkpoint into models/ and update the card")
    pub.add_argument("source", type=Path, help="run checkpoint, e.g. runs/ll/checkpoint.pt")
    pub.add_argument("target", type=Path, help="e.g. models/ll.pt")
    pub.add_argument("--summary", type=Path, help="JSON object of figures to put on the card")

    ev = sub.add_parser("pew-eval", help="held-out accuracy of a PEW checkpoint")
    ev.add_argument("--data", default="data/pew", help="PEW data set directory")
    ev.add_argument("--checkpoint", default="models/pew_lite.pt", help="PEW checkpoint")
    ev.add_argument("--occupancy-only", type=Path, help="checkpoint of the occupancy-only ablation")
    ev.add_argument("--rgb-only", type=Path, help="checkpoint of the RGB-only ablation")
    ev.add_argument("--limit", type=int, help="evaluate on at most this many held-out samples")
    ev.add_argument("--json", type=Path, help="write the report here")
    lle = sub.add_parser("ll-eval", help="greedy LL success on subgoals in held-out worlds")
    lle.add_argument("--checkpoint", type=Path, default=Path("models/ll.pt"), help="LL checkpoint")
    lle.add_argument(
        "--worlds",
        default="val",
        help="world entries as for 'pew-nav eval' (default: the val suite, where LL "
        "checkpoints are chosen; the test worlds are for reporting only)",
    )
    lle.add_argument("--episodes", type=int, default=400)
    lle.add_argument("--seed", type=int, default=0)
    lle.add_argument(
        "--actuation",
        choices=tuple(ACTUATIONS),
        default="ideal",
        help="ideal: the command is the motion (training's default); robot: dynamics drawn "
        "per episode from sim_bridge.grid.actuation.ROBOT_RANGES",
    )
    lle.add_argument(
        "--chain",
        type=float,
        default=0.0,
        help="probability that an arrival's next subgoal starts where it ended, moving, as under "
        "an HL (default 0: every subgoal from rest at a random pose)",
    )
    lle.add_argument(
        "--collision-margin",
        type=float,
        default=0.0,
        metavar="M",
        help="count a collision already M metres from an occupied cell (default 0: overlap, "
        "as in training; the robust presets train with 0.01)",
    )
    lle.add_argument("--json", type=Path, help="write the report here")
    return parser


def _reward_arg(text: str) -> dict[str, float]:
    from training.envs.flat import parse_reward

    try:
        return parse_reward(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _run(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"{PROG} {args.what}: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    return _commands()[args.what](args)


def _commands() -> dict[str, Callable[[argparse.Namespace], int]]:
    """Subcommand -> what runs it: each builds its command's one config and calls its trainer
    (or tool) with it."""
    from training.methods import FLAT_METHODS, HL_METHODS

    return {
        "pew-data": _pew_data,
        "pew": _pew,
        "ll": _ll,
        **dict.fromkeys(HL_METHODS, _hl),
        **dict.fromkeys(FLAT_METHODS, _flat),
        "publish": _publish,
        "pew-eval": _pew_eval,
        "ll-eval": _ll_eval,
    }


def _pew_data(args: argparse.Namespace) -> int:
    from training.pew.data import DATA_PRESETS, PewDataConfig, generate

    cfg = build_config(PewDataConfig, args, DATA_PRESETS[args.preset])
    if args.ray is None:
        generate(cfg, workers=1 if args.workers is None else args.workers)
        return 0
    from training.cluster.pew_data import make_shards

    tasks = 0 if args.workers is None else args.workers  # 0: one per cluster CPU
    generate(cfg, make_shards=functools.partial(make_shards, address=args.ray, workers=tasks))
    return 0


def _pew(args: argparse.Namespace) -> int:
    from training.pew.train import PRESETS, PewTrainConfig, train

    path = train(build_config(PewTrainConfig, args, PRESETS[args.preset]))
    print(f"checkpoint: {path}")
    return 0


def _ll(args: argparse.Namespace) -> int:
    from training.ll_train import resolve, run

    cfg = resolve(args.preset, args.out, args.seed)
    print(f"checkpoint: {run(cfg, collect=collection(args))}")
    return 0


def _hl(args: argparse.Namespace) -> int:
    from training.methods import hl_config, train_hl

    # A switch given turns its setting on; one not given leaves the preset's (hl_config).
    given = {"no_turn_back": args.no_turn_back, "double": args.double_dqn, "shield": args.shield}
    cfg = hl_config(
        args.what,
        args.preset,
        args.ll,
        args.pew,
        out=args.out,
        seed=args.seed,
        pew_source=args.pew_source,
        init=args.init,
        **{name: True for name, on in given.items() if on},
    )
    print(f"checkpoint: {train_hl(cfg, collect=collection(args))}")
    return 0


def _flat(args: argparse.Namespace) -> int:
    from training.methods import flat_config, train_flat

    cfg = flat_config(args.what, args.preset, out=args.out, seed=args.seed, reward=args.reward)
    print(f"checkpoint: {train_flat(cfg, collect=collection(args))}")
    return 0


def _publish(args: argparse.Namespace) -> int:
    import json

    from training.publish import publish

    summary = json.loads(args.summary.read_text()) if args.summary else None
    print(f"published: {publish(args.source, args.target, summary)}")
    return 0


def _pew_eval(args: argparse.Namespace) -> int:
    from training.pew.evaluate import evaluate_checkpoints, format_report, write_report

    ablations = {
        name: path
        for name, path in (("occupancy-only", args.occupancy_only), ("rgb-only", args.rgb_only))
        if path
    }
    report = evaluate_checkpoints(Path(args.data), Path(args.checkpoint), ablations, args.limit)
    print(format_report(report))
    if args.json:
        write_report(report, args.json)
    return 0


def _ll_eval(args: argparse.Namespace) -> int:
    import json

    from training.evaluation.ll_eval import evaluate_ll

    if not args.checkpoint.exists():
        raise FileNotFoundError(f"no LL checkpoint at {args.checkpoint}")
    worlds = tuple(w for w in args.worlds.split(",") if w)
    report = evaluate_ll(
        args.checkpoint,
        worlds,
        args.episodes,
        args.seed,
        actuation=args.actuation,
        chain=args.chain,
        collision_margin_m=args.collision_margin,
    )
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0

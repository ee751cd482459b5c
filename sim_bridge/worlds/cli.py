"""``pew-nav world``: show, draw and list worlds.

    pew-nav world show NAME | --seed N [--png FILE] [--json]
    pew-nav world list [--json]

NAME is a named world (``test-a``, ``val-03``, ``procgen-test-12``), a seed (``123``), a ROS
map YAML path or a Gazebo SDF world path (``.world``, ``.sdf``). Usage errors print one
``pew-nav world: error: ...`` line on stderr and return 2; a world that cannot be loaded or a
picture that cannot be written returns 1, also with one line and no traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from pew_runtime.cli.args import Parser, UsageError, guard
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.draw import describe, draw_world
from sim_bridge.worlds.splits import (
    NAMED_WORLDS,
    SUITES,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    WORLD_GROUPS,
)

PROG = "pew-nav world"


def _parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description="Show, draw and list pew-nav worlds.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    show = sub.add_parser("show", help="summarise one world, optionally draw it")
    show.add_argument(
        "name", nargs="?", help="world name, seed, ROS map .yaml or Gazebo SDF .world/.sdf path"
    )
    show.add_argument("--seed", type=int, help="generate the world of this seed")
    show.add_argument("--png", metavar="FILE", help="write a picture of the world here")
    show.add_argument("--json", action="store_true", help="print describe() as JSON")
    listing = sub.add_parser("list", help="named worlds and the train/val/test splits")
    listing.add_argument("--json", action="store_true", help="print as JSON")
    return parser


def _summary(info: dict[str, Any]) -> str:
    width, height = info["size_m"]
    seed = "none" if info["seed"] is None else info["seed"]
    kinds = ", ".join(f"{k} {n}" for k, n in info["obstacles_by_kind"].items()) or "none"
    rooms = ", ".join(info["room_names"]) or "none marked"
    lines = [
        f"{info['name']} ({info['split']}, seed {seed})",
        f"  free floor  {info['area_m2']:.1f} m^2 in a {width:g} x {height:g} m plan",
        f"  rooms       {info['rooms']} ({rooms})",
        f"  obstacles   {info['obstacles']} ({kinds}), {info['boxes']} boxes in all",
    ]
    return "\n".join(lines)


def _show(args: argparse.Namespace) -> int:
    if (args.name is None) == (args.seed is None):
        raise UsageError("show needs exactly one of NAME or --seed N")
    try:
        world = load_world(args.seed if args.seed is not None else args.name)
    except (ValueError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    info = describe(world)
    if args.png is not None:
        try:
            draw_world(world, args.png)
        except OSError as exc:
            print(f"{PROG}: error: cannot write {args.png}: {exc.strerror or exc}", file=sys.stderr)
            return 1
    print(json.dumps(info, indent=2) if args.json else _summary(info))
    if args.png is not None and not args.json:
        print(f"  picture     {args.png}")
    return 0


def _list(args: argparse.Namespace) -> int:
    named = []
    for name, spec in NAMED_WORLDS.items():
        info = describe(load_world(name))
        named.append(
            {
                **info,
                "target_area_m2": spec.area_m2,
                "target_rooms": spec.rooms,
                "mirrors": spec.mirrors,
                "split": spec.split,
                "style": spec.style,
            }
        )
    split = {
        "train_seeds": [TRAIN_SEEDS.start, TRAIN_SEEDS.stop - 1],
        "val_seeds": [VAL_SEEDS.start, VAL_SEEDS.stop - 1],
        "test_seeds": [TEST_SEEDS.start, TEST_SEEDS.stop - 1],
        "suites": {k: list(v) for k, v in SUITES.items()},
        "groups": {k: list(v) for k, v in WORLD_GROUPS.items()},
    }
    if args.json:
        print(json.dumps({"named": named, "split": split}, indent=2))
        return 0
    print(
        f"{'name':16} {'split':5} {'style':5} {'seed':>8} {'area m^2':>9} {'target':>7} "
        f"{'rooms':>5}  mirrors"
    )
    for w in named:
        print(
            f"{w['name']:16} {w['split']:5} {w['style']:5} {w['seed']:>8} {w['area_m2']:>9.1f} "
            f"{w['target_area_m2']:>7.0f} {w['target_rooms']:>5}  {w['mirrors']}"
        )
    print(
        f"train: seeds {TRAIN_SEEDS.start}..{TRAIN_SEEDS.stop - 1} (trainers draw only here)\n"
        f"val:   the val-NN suite above and seeds {VAL_SEEDS.start}..{VAL_SEEDS.stop - 1} "
        "(every checkpoint choice, early stop and tuning)\n"
        f"test:  test-a/b/c, procgen-test-NN and scan-test-NN (seeds {TEST_SEEDS.start}.."
        f"{TEST_SEEDS.stop - 1}), for reporting only\n"
        "style scan: the home as a SLAM map shows it (sim_bridge/worlds/scanned_map.py)\n"
        "suites for --worlds: val, procgen-test, val-scan, scan-test (pooled: episode k in "
        "world k mod n); "
        "group: test = test-a,test-b,test-c,procgen-test"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point for ``pew-nav world``; returns the exit status."""
    return guard(PROG, lambda: _dispatch(sys.argv[1:] if argv is None else argv))


def _dispatch(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return _show(args) if args.command == "show" else _list(args)


if __name__ == "__main__":
    sys.exit(main())

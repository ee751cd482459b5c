"""The one console script, ``pew-nav``: a thin dispatcher to each subcommand's own ``main``.

Subcommands live next to the code they drive and are imported lazily by module name, so the
onboard runtime installs and runs without torch or pybullet: ``pew-nav run`` never imports
them, and a subcommand whose extra is missing says which extra to install.
"""

from __future__ import annotations

import importlib
import sys

OWN_PACKAGES = ("pew_runtime", "sim_bridge", "training", "export")

# name -> (module with a ``main(argv) -> int``, extra it needs, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "world": ("sim_bridge.world_cli", "sim", "show, draw and list worlds"),
    "sim": ("sim_bridge.bridge_cli", "sim", "run the pybullet robot bridge over zenoh"),
    "eval": ("training.eval_cli", "train", "evaluate methods on held-out worlds (Tables I, II)"),
    "train": ("training.cli", "train", "generate data, train and evaluate the learned models"),
    "export": ("export.cli", "export", "export checkpoints to ONNX with the runtime's contract"),
    "run": ("pew_runtime.run_cli", "runtime", "run the onboard runtime"),
    "replay": ("pew_runtime.replay_cli", "runtime", "replay a recorded bag in lockstep, compare"),
    "demo": ("sim_bridge.demo", "sim", "bridge + runtime over loopback zenoh: drive to a goal"),
    "bench": ("export.bench_cli", "export", "latency benchmark: models, runtime end to end, loops"),
}


# ``pew-nav <command> <sub>`` routed elsewhere than the command's own module: the pipeline runs
# every training stage and then the export, so it lives in the export layer.
NESTED: dict[tuple[str, str], tuple[str, str]] = {
    ("train", "pipeline"): ("export.train_pipeline", "export"),
}


def _usage() -> str:
    lines = ["usage: pew-nav <command> [options]", "", "commands:"]
    width = max(len(name) for name in SUBCOMMANDS)
    for name, (_, _, text) in SUBCOMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {text}")
    lines.append("")
    lines.append("'pew-nav <command> --help' shows a command's options.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"pew-nav: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, extra, _ = SUBCOMMANDS[name]
    if rest and (name, rest[0]) in NESTED:
        (module_name, extra), rest = NESTED[(name, rest[0])], rest[1:]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] in OWN_PACKAGES:
            raise  # our own module is missing: a packaging bug, not a missing extra
        print(
            f"pew-nav {name}: needs the '{extra}' extra ({exc.name} is not installed): "
            f"pip install 'pew-nav[{extra}]'",
            file=sys.stderr,
        )
        return 2
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())

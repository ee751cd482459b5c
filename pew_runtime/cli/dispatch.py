"""The one console script, ``pew-nav``: a dispatcher to the subcommands packages register.

Each package registers its subcommands under the entry-point group ``pew_nav.commands`` (as
``ros2cli`` registers its verbs), pointing at a :class:`~pew_runtime.cli.args.Command` in a
light ``subcommands`` module of its own. The dispatcher names no package above it: it loads the
one entry point a command line asks for and imports that command's module only then, so
``pew-nav run`` on a robot never imports torch or pybullet, and a subcommand whose extra is
missing says which extra to install. A nested route (``pew-nav train pipeline``, which lives in
the export layer) is an entry point whose name holds both words, ``train.pipeline``.
"""

from __future__ import annotations

import sys
from importlib import metadata

from pew_runtime.cli.args import Command

ENTRY_POINT_GROUP = "pew_nav.commands"
OWN_PACKAGES = ("pew_runtime", "sim_bridge", "training", "export", "benchmarks")


def commands() -> dict[str, Command]:
    """Every registered command, by its route (``"run"``, ``"train pipeline"``)."""
    found: dict[str, Command] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        command = ep.load()
        if not isinstance(command, Command):
            raise TypeError(f"entry point {ep.name} = {ep.value} is not a pew-nav Command")
        found[ep.name.replace(".", " ")] = command
    return found


def _entry(route: str) -> Command | None:
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP, name=route.replace(" ", ".")):
        command = ep.load()
        if isinstance(command, Command):
            return command
    return None


def _usage() -> str:
    top = {name: c for name, c in commands().items() if " " not in name}
    lines = ["usage: pew-nav <command> [options]", "", "commands:"]
    width = max((len(name) for name in top), default=0)
    for name in sorted(top):
        lines.append(f"  {name.ljust(width)}  {top[name].help}")
    lines.append("")
    lines.append("'pew-nav <command> --help' shows a command's options.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    command = _entry(f"{name} {rest[0]}") if rest and not rest[0].startswith("-") else None
    if command is not None:
        rest = rest[1:]
    else:
        command = _entry(name)
    if command is None:
        print(f"pew-nav: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        run = command.load()
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] in OWN_PACKAGES:
            raise  # our own module is missing: a packaging bug, not a missing extra
        print(
            f"pew-nav {name}: needs the '{command.extra}' extra ({exc.name} is not installed): "
            f"pip install 'pew-nav[{command.extra}]'",
            file=sys.stderr,
        )
        return 2
    return int(run(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())

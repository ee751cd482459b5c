"""What every ``pew-nav`` subcommand's ``main`` shares: bad input is one line and exit status 2.

A subcommand builds its parser from :class:`Parser`, raises :class:`UsageError` for a bad
command line or config, and wraps its body in :func:`guard`::

    def main(argv: list[str] | None = None) -> int:
        return guard(PROG, lambda: run(build_parser().parse_args(argv)))

so a user sees ``pew-nav run: error: --ns 'bad ns': ...`` instead of a traceback or argparse's
usage dump, and ``main`` returns the status instead of raising ``SystemExit`` (tests call it).
Exit statuses: 0 done (and ``--help``), 1 the command ran and failed (each command documents
when), 2 bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import NoReturn

USAGE_STATUS = 2


class UsageError(Exception):
    """Bad command line, config or input: one line for the user, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse that raises instead of printing usage and exiting, so main() owns the message
    and the exit status. Pass ``parser_class=Parser`` to ``add_subparsers`` as well."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        raise UsageError(message)


def error(prog: str, message: object) -> None:
    """The one-line error every subcommand prints: ``PROG: error: MESSAGE`` on stderr."""
    print(f"{prog}: error: {message}", file=sys.stderr)


def guard(prog: str, body: Callable[[], int]) -> int:
    """Run a subcommand's body: a :class:`UsageError` becomes one line and status 2, ``--help``
    (argparse's ``SystemExit``) its status."""
    try:
        return body()
    except UsageError as exc:
        error(prog, exc)
        return USAGE_STATUS
    except SystemExit as exc:  # --help
        return int(exc.code or 0)


@dataclass(frozen=True)
class Command:
    """One ``pew-nav`` subcommand as a package registers it (entry-point group
    ``pew_nav.commands``): its one-line help, the extra it needs, and ``"module:function"``,
    its ``main(argv) -> int``, a module of the registering package, imported only when the
    command runs."""

    help: str
    extra: str
    target: str

    def load(self) -> Callable[[list[str]], int]:
        module_name, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module_name), attr or "main")

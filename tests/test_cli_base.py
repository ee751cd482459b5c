"""Every subcommand answers bad input the same way: one line ``PROG: error: ...``, status 2,
no usage dump and no traceback; ``--help`` is status 0 (pew_runtime.cli.args)."""

from __future__ import annotations

import pytest

from pew_runtime.cli import dispatch as cli
from pew_runtime.cli.args import Parser, UsageError, error, guard


def test_guard_turns_usage_errors_into_one_line_and_status_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    def bad() -> int:
        raise UsageError("--x must be > 0, got -1")

    assert guard("pew-nav x", bad) == 2
    assert capsys.readouterr().err == "pew-nav x: error: --x must be > 0, got -1\n"
    assert guard("pew-nav x", lambda: 7) == 7
    error("pew-nav x", "zenoh: closed")
    assert capsys.readouterr().err == "pew-nav x: error: zenoh: closed\n"


def test_parser_raises_instead_of_exiting() -> None:
    p = Parser(prog="pew-nav x")
    p.add_argument("--n", type=int)
    with pytest.raises(UsageError, match="argument --n: invalid int value: 'many'"):
        p.parse_args(["--n", "many"])


@pytest.mark.parametrize("name", sorted(n for n in cli.commands() if " " not in n))
def test_each_subcommand_refuses_an_unknown_option_in_one_line(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    main = cli.commands()[name].load()
    assert main(["--no-such-option"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"pew-nav {name}: error: "), err
    assert "--no-such-option" in err[0] or "required" in err[0], err


@pytest.mark.parametrize("name", sorted(n for n in cli.commands() if " " not in n))
def test_each_subcommand_help_is_status_0(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    main = cli.commands()[name].load()
    assert main(["--help"]) == 0
    assert "usage: pew-nav" in capsys.readouterr().out

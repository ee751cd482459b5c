"""The import layers hold: benchmarks -> export -> training -> sim_bridge -> pew_runtime, and
the onboard runtime imports no torch, pybullet, numba or matplotlib.

The static part is import-linter's, with the contracts in pyproject.toml. What it cannot see
are the subcommands ``pew_runtime.cli.dispatch`` imports by name at run time; those are checked
here.
"""

from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

import pytest
from importlinter.cli import EXIT_STATUS_SUCCESS, lint_imports

from pew_runtime.cli import dispatch as cli

ROOT = Path(__file__).resolve().parents[1]

# The extra a subcommand needs -> the packages its module may live in. ``pew-nav run`` on a
# robot has only the base install, so a "runtime" subcommand must live in pew_runtime itself;
# the benchmarks (``pew-nav bench``) need the export extra's torch and onnx.
PACKAGE_OF_EXTRA = {
    "runtime": ("pew_runtime",),
    "sim": ("sim_bridge",),
    "train": ("training",),
    "export": ("export", "benchmarks"),
}


def test_import_linter_contracts_are_kept(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)  # the root packages are found from the repository root
    status = lint_imports(config_filenames=(str(ROOT / "pyproject.toml"),), no_cache=True)
    out = capsys.readouterr().out
    assert status == EXIT_STATUS_SUCCESS, out
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    by_id = {c["id"]: c for c in contracts["contracts"]}
    layers = ["benchmarks", "export", "training", "sim_bridge", "pew_runtime"]
    assert by_id["layers"]["layers"] == layers
    assert {"torch", "pybullet", "numba", "matplotlib"} <= set(
        by_id["runtime-light"]["forbidden_modules"]
    )
    for contract in by_id.values():  # each one was checked, not skipped
        assert f"{contract['name']} KEPT" in out, out


# Every registered subcommand (entry-point group ``pew_nav.commands``), nested routes included
# (``pew-nav train pipeline`` lives in export): its module lives in the package its extra
# installs, and has a ``main``.
COMMANDS = cli.commands()


def test_every_subcommand_is_registered() -> None:
    assert set(COMMANDS) == {
        "run",
        "replay",
        "world",
        "sim",
        "demo",
        "train",
        "eval",
        "export",
        "bench",
        "doctor",
        "train pipeline",
    }


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_registered_subcommands_resolve_inside_their_layer(name: str) -> None:
    command = COMMANDS[name]
    module_name = command.target.partition(":")[0]
    top = module_name.split(".")[0]
    assert top in cli.OWN_PACKAGES, f"{name}: {module_name} is outside the project"
    assert command.extra in PACKAGE_OF_EXTRA, f"{name}: unknown extra {command.extra!r}"
    want = PACKAGE_OF_EXTRA[command.extra]
    assert top in want, f"{name}: {module_name} is in {top}; its extra installs {want}"
    assert importlib.util.find_spec(module_name) is not None, f"{name}: no module {module_name}"
    assert callable(command.load()), f"{name}: {command.target} is not callable"


def test_the_dispatcher_runs_a_nested_route_and_refuses_an_unknown_one(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["train", "pipeline", "--help"]) == 0
    assert "usage: pew-nav train pipeline" in capsys.readouterr().out
    assert cli.main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err

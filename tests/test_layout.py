"""The layout's rules that import-linter cannot state: no module imports another module's private
names, the node's tick code needs no zenoh, and the wire's fast codec imports one way."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pew_runtime", "sim_bridge", "training", "export", "benchmarks")


def _module_of(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, str]]:
    """(module, name) for every ``from module import name`` in ``path``, at any depth."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found += [(node.module, alias.name) for alias in node.names]
        elif isinstance(node, ast.Import):
            found += [(alias.name, "") for alias in node.names]
    return found


def _sources() -> list[Path]:
    return [p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))]


def private_imports() -> list[str]:
    """Every place a project module imports a private name of another project module."""
    found = []
    for path in _sources():
        for module, name in _imports(path):
            if module.split(".")[0] in PACKAGES and name.startswith("_"):
                found.append(f"{_module_of(path)} imports {module}.{name}")
    return found


def test_no_module_imports_another_modules_private_names() -> None:
    assert private_imports() == []


def test_the_checker_sees_a_private_import(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text("from sim_bridge.grid.fast_backend import _hidden\n")
    assert _imports(probe) == [("sim_bridge.grid.fast_backend", "_hidden")]


def test_the_nodes_tick_code_needs_no_zenoh() -> None:
    """Only the bindings beside the transport talk to zenoh: streams, ticks, lockstep and
    diagnostics run on any feed (tests and replays offer messages directly)."""
    node = ROOT / "pew_runtime" / "node"
    zenoh_free = ("inputs", "runtime", "lockstep", "diagnostics", "navigator", "goals", "loops")
    for name in (*zenoh_free, "faults", "loop_threads", "commands"):
        modules = {m for m, _ in _imports(node / f"{name}.py")}
        zenoh = {
            m
            for m in modules
            if m == "zenoh"
            or m.startswith(
                ("zenoh.", "pew_runtime.wire.transport", "pew_runtime.node.zenoh_runtime")
            )
        }
        assert not zenoh, f"pew_runtime/node/{name}.py imports {zenoh}"
    assert "zenoh" in {m for m, _ in _imports(node / "zenoh_runtime.py")}


def test_the_fast_codec_and_the_codec_import_one_way() -> None:
    """cdr_fast takes the types and stamp arithmetic only; the codec imports cdr_fast; either
    may be imported first."""
    wire = ROOT / "pew_runtime" / "wire"
    fast = {m for m, _ in _imports(wire / "cdr_fast.py") if m.startswith("pew_runtime.")}
    assert fast <= {"pew_runtime.wire.types", "pew_runtime.wire.stamps"}, fast
    assert ("pew_runtime.wire", "cdr_fast") in _imports(wire / "codec.py")
    for first in ("pew_runtime.wire.cdr_fast", "pew_runtime.wire.codec"):
        code = (
            f"import {first}; from pew_runtime.wire.types import Scan; "
            "from pew_runtime.wire.codec import decode, encode; "
            "import numpy as np; from pew_runtime.contract.spec import DEFAULT_SPEC as s; "
            "m = Scan.for_spec(1.5, np.ones(s.lidar.beams, np.float32), s); "
            "assert decode(Scan, encode(m)) == m"
        )
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60)

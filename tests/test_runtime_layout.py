"""The seams of the runtime and messages packages: what each module may import, and the old
import paths still working (``from pew_runtime.runtime import X``, ``from pew_runtime.messages
import X``)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import pew_runtime.messages
import pew_runtime.runtime

ROOT = Path(__file__).resolve().parents[1] / "pew_runtime"


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports at module level or inside functions (absolute names)."""
    found: set[str] = set()
    package = "pew_runtime." + ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the file's package
                parts = package.rstrip(".").split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names}
    return found


@pytest.mark.parametrize("name", sorted(pew_runtime.runtime.__all__))
def test_old_runtime_import_path_gives_every_public_name(name: str) -> None:
    assert getattr(pew_runtime.runtime, name) is not None


@pytest.mark.parametrize("name", sorted(pew_runtime.messages.__all__))
def test_old_messages_import_path_gives_every_public_name(name: str) -> None:
    assert getattr(pew_runtime.messages, name) is not None


def test_runtime_modules_need_no_zenoh() -> None:
    """Only the bindings beside the transport talk to zenoh: streams, ticks, lockstep and
    diagnostics run on any feed (tests and replays offer messages directly)."""
    modules = sorted((ROOT / "runtime").glob("*.py"))
    assert {p.name for p in modules} >= {"inputs.py", "core.py", "lockstep.py", "diagnostics.py"}
    for path in modules:
        if path.name == "__init__.py":
            continue  # re-exports the bindings for the old import path
        zenoh = {m for m in _imports(path) if m == "zenoh" or m.startswith("zenoh.")}
        assert not zenoh, f"{path.name} imports {zenoh}"
        assert not any(m.startswith("pew_runtime.zenoh_runtime") for m in _imports(path))
    assert "zenoh" in _imports(ROOT / "zenoh_runtime.py")


def test_cdr_fast_and_the_codec_import_one_way() -> None:
    """cdr_fast takes the types and stamp arithmetic only; the codec imports cdr_fast. Nothing in
    the messages package imports the package itself (its __init__), so there is no cycle."""
    fast = {m for m in _imports(ROOT / "cdr_fast.py") if m.startswith("pew_runtime.")}
    assert {m.rsplit(".", 1)[0] for m in fast if m.count(".") >= 3} <= {
        "pew_runtime.messages.types",
        "pew_runtime.messages.stamps",
    }
    assert "pew_runtime.messages" not in fast and "pew_runtime.messages.codec" not in fast
    assert "pew_runtime.cdr_fast" in _imports(ROOT / "messages" / "codec.py")
    for path in (ROOT / "messages").glob("*.py"):
        if path.name != "__init__.py":
            assert "pew_runtime.messages" not in _imports(path), path.name
    # and either module may be imported first
    for first in ("pew_runtime.cdr_fast", "pew_runtime.messages.codec", "pew_runtime.messages"):
        code = (
            f"import {first}; from pew_runtime.messages import Scan, decode, encode; "
            "import numpy as np; from pew_runtime.spec import DEFAULT_SPEC as s; "
            "m = Scan.for_spec(1.5, np.ones(s.lidar.beams, np.float32), s); "
            "assert decode(Scan, encode(m)) == m"
        )
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60)

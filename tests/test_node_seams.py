"""The onboard node's collaborators meet at named, public interfaces: no module in
pew_runtime/node reads another object's private attributes, and lockstep knows the runtime only
through the protocol it declares."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

from helpers import fake_runtime

from pew_runtime.node.lockstep import SteppedRuntime
from pew_runtime.node.loops import FakeClock

NODE = Path(__file__).resolve().parents[1] / "pew_runtime" / "node"


def private_reads(source: str, filename: str) -> list[str]:
    """Every ``x._name`` (and ``getattr(x, "_name")``) in ``source`` where ``x`` is not
    ``self``, ``cls`` or ``super()``: an object's private state read from outside it."""

    def own(value: ast.expr) -> bool:
        if isinstance(value, ast.Name):
            return value.id in ("self", "cls")
        return (
            isinstance(value, ast.Call)
            and isinstance(value.func, ast.Name)
            and value.func.id == "super"
        )

    def private(name: str) -> bool:
        return name.startswith("_") and not name.startswith("__")

    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Attribute) and private(node.attr) and not own(node.value):
            found.append(f"{filename}:{node.lineno}: {ast.unparse(node)}")
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "setattr", "hasattr")
            and len(node.args) >= 2
            and isinstance(name := node.args[1], ast.Constant)
            and isinstance(name.value, str)
            and private(name.value)
            and not own(node.args[0])
        ):
            found.append(f"{filename}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_no_node_module_reads_another_objects_private_attributes() -> None:
    found = []
    for path in sorted(NODE.rglob("*.py")):
        found += private_reads(path.read_text(), str(path.relative_to(NODE.parents[1])))
    assert found == []


def test_the_checker_sees_private_reads_and_allows_an_objects_own() -> None:
    probe = """
class A:
    def f(self, rt, other):
        self._a = type(self)._n  # type(self) is not self: flagged
        with rt._lock:
            other._pew = getattr(rt, "_now")()
        super()._hook()
        return self._b, self.__class__, rt.public, getattr(rt, "public")
"""
    assert private_reads(probe, "probe.py") == [
        "probe.py:4: type(self)._n",
        "probe.py:5: rt._lock",
        "probe.py:6: other._pew",
        "probe.py:6: getattr(rt, '_now')",
    ]


def test_lockstep_knows_the_runtime_only_by_its_protocol() -> None:
    """lockstep imports nothing of the runtime module, and the runtime has every member the
    protocol names, with the protocol's parameters."""
    tree = ast.parse((NODE / "lockstep.py").read_text())
    imported = {
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
    }
    assert "pew_runtime.node.runtime" not in imported
    rt, _ = fake_runtime(FakeClock())
    members = [n for n in vars(SteppedRuntime) if not n.startswith("_")]
    assert {"inputs_now", "ll_tick", "stop_stale", "stopping"} <= set(members)
    for name in members:
        assert hasattr(rt, name), name
        wanted = getattr(SteppedRuntime, name)
        if inspect.isfunction(wanted):
            have = inspect.signature(getattr(rt, name)).parameters
            want = list(inspect.signature(wanted).parameters)[1:]  # less self
            assert list(have) == want, name

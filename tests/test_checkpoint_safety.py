"""Issue 12, defect 8: checkpoints load with ``torch.load(weights_only=True)``; no code runs.

Training (resume), export and publish used ``weights_only=False``, so a crafted checkpoint
ran code when loaded. Checkpoints now hold tensors and plain data only, every loader reads them
weights-only, and anything else is refused with a message saying how to convert a trusted file.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.nets.checkpoint import (
    build_network,
    convert_checkpoint,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from training.publish import publish
from training.rl.replay import ReplayBuffer

REPO = Path(__file__).resolve().parent.parent


class _Payload:
    """What a crafted checkpoint carries: unpickling it calls ``Path.touch(marker)``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.touch, (self.marker,))


def crafted(path: Path, marker: Path) -> Path:
    net = {"hidden": 8}
    model = build_network("ll", DEFAULT_SPEC, net)
    state = {"role": "ll", "model": model.state_dict(), "net": net,
             "spec": DEFAULT_SPEC.to_dict(), "config": {"x": _Payload(marker)}}  # fmt: skip
    torch.save(state, path)
    return path


@pytest.mark.parametrize(
    "pt",
    sorted((REPO / "models").rglob("*.pt")),  # the experiment checkpoints under models/ too
    ids=lambda p: str(p.relative_to(REPO / "models")),
)
def test_every_shipped_checkpoint_loads_weights_only(pt: Path) -> None:
    state = torch.load(pt, weights_only=True, map_location="cpu")
    assert {"role", "model", "net", "spec"} <= set(state)
    module, _, _ = load_checkpoint(pt)
    assert sum(p.numel() for p in module.parameters()) > 0


def test_a_crafted_checkpoint_is_refused_and_runs_nothing(tmp_path: Path) -> None:
    marker = tmp_path / "code_ran"
    path = crafted(tmp_path / "evil.pt", marker)
    for load in (load_checkpoint, read_checkpoint):
        with pytest.raises(ValueError, match="not a weights-only checkpoint") as info:
            load(path)
        assert "--convert" in str(info.value) and str(path) in str(info.value)
    with pytest.raises(ValueError, match="not a weights-only checkpoint"):
        publish(path, tmp_path / "out" / "evil.pt")  # publish reads it the same way
    assert not marker.exists()  # the payload never ran


def test_saved_checkpoints_hold_only_tensors_and_plain_data(tmp_path: Path) -> None:
    # What the trainers save: state dicts, optimiser state, a replay buffer (numpy arrays),
    # learning-curve lists with numpy scalars, a label mean (numpy).
    net = {"hidden": 8}
    model = build_network("ll", DEFAULT_SPEC, net)
    opt = torch.optim.Adam(model.parameters())
    model(torch.zeros(1, DEFAULT_SPEC.ll_obs_dim)).sum().backward()
    opt.step()
    buffer = ReplayBuffer(16, 3, (2,))
    for i in range(5):
        buffer.add(np.full((1, 3), i, np.float32), np.ones((1, 2), np.float32),
                   np.array([0.5], np.float32), np.zeros((1, 3), np.float32),
                   np.array([0.99], np.float32))  # fmt: skip
    path = save_checkpoint(
        tmp_path / "c.pt", role="ll", model=model, net=net, spec=DEFAULT_SPEC,
        config={"seed": 3, "hidden": (8,)}, step=5, wall_s=1.5,
        label_mean=np.arange(45, dtype=np.float32).reshape(9, 5),
        history={"loss": [np.float64(0.25), 0.5]},
        train_state={"opt": opt.state_dict(), "buffer": buffer.state(), "updates": np.int64(7)},
    )  # fmt: skip
    state = torch.load(path, weights_only=True)
    assert state["history"]["loss"] == [0.25, 0.5] and state["train_state"]["updates"] == 7
    np.testing.assert_array_equal(np.asarray(state["label_mean"]), np.arange(45).reshape(9, 5))
    again = ReplayBuffer(16, 3, (2,))
    again.load(state["train_state"]["buffer"])  # resuming takes the tensors as arrays
    np.testing.assert_array_equal(again.obs[:5], buffer.obs[:5])
    torch.optim.Adam(model.parameters()).load_state_dict(state["train_state"]["opt"])
    with pytest.raises(TypeError, match="tensors and plain data only"):
        save_checkpoint(tmp_path / "d.pt", role="ll", model=model, net=net, spec=DEFAULT_SPEC,
                        config={"obj": object()}, step=0, wall_s=0.0)  # fmt: skip


def test_a_trusted_old_checkpoint_converts_in_place(tmp_path: Path) -> None:
    net = {"hidden": 8}
    model = build_network("ll", DEFAULT_SPEC, net)
    old = {"role": "ll", "model": model.state_dict(), "net": net, "spec": DEFAULT_SPEC.to_dict(),
           "label_mean": np.ones(3)}  # fmt: skip
    torch.save(old, tmp_path / "old.pt")  # numpy inside: not weights-only
    with pytest.raises(ValueError, match="not a weights-only"):
        read_checkpoint(tmp_path / "old.pt")
    assert convert_checkpoint(tmp_path / "old.pt") is True
    assert convert_checkpoint(tmp_path / "old.pt") is False  # already done
    state = torch.load(tmp_path / "old.pt", weights_only=True)
    assert torch.equal(state["label_mean"], torch.ones(3, dtype=torch.float64))


def test_no_loader_unpickles_objects() -> None:
    # The one weights_only=False left is convert_checkpoint, run only on request.
    hits = []
    for path in [*REPO.glob("training/**/*.py"), *REPO.glob("export/**/*.py"), *REPO.glob("*.py")]:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"weights_only\s*=\s*False", line):
                hits.append(f"{path.relative_to(REPO)}:{n}")
    assert hits == [f"training/nets/checkpoint.py:{_convert_line()}"], hits


def _convert_line() -> int:
    text = (REPO / "training" / "nets" / "checkpoint.py").read_text().splitlines()
    return next(i for i, line in enumerate(text, 1) if "weights_only=False" in line)

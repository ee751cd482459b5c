"""A robot without a camera (sensors.camera = false, the TurtleBot3 Burger's profile) runs the
lidar-only HL: chosen from the model set at start, said so on stderr, and refused with the
reason when the model set has none."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from pew_runtime.contract.models import ModelError
from pew_runtime.contract.roles import LIDAR_ROLES, PEW_HRL_ROLES
from pew_runtime.node import run_cli
from pew_runtime.node.config import RuntimeConfig, SensorsConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.runtime import Runtime
from tests.helpers import REPO, SPEC, MemoryOutputs, stub_models

MODELS = REPO / "models"  # the shipped set lists both hl and hl-lidar


def _no_lidar_hl(tmp_path: Path) -> Path:
    manifest = json.loads((MODELS / "manifest.json").read_text())
    manifest["models"] = [m for m in manifest["models"] if m["role"] != "hl-lidar"]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return tmp_path


def test_no_camera_chooses_the_lidar_only_hl(tmp_path: Path) -> None:
    assert run_cli.choose_hl(MODELS, camera=True)[0] == PEW_HRL_ROLES
    roles, why = run_cli.choose_hl(MODELS, camera=False)
    assert roles == LIDAR_ROLES and "sensors.camera = false" in why
    with pytest.raises(ModelError, match="needs the lidar-only HL"):
        run_cli.choose_hl(_no_lidar_hl(tmp_path), camera=False)


def test_the_runtime_drives_hl_lidar_without_a_camera() -> None:
    clock = FakeClock()
    cfg = RuntimeConfig(sensors=SensorsConfig(camera=False))
    stubs = stub_models()
    models = {**stubs, "hl-lidar": stubs["hl"]}  # both HLs given: no camera picks hl-lidar
    inputs = Inputs.create(SPEC, cfg, clock)
    rt = Runtime(models, inputs, MemoryOutputs(clock), SPEC, cfg, clock=clock)
    assert rt.hl_role == "hl-lidar" and not rt.uses_pew
    with pytest.raises(ValueError, match="needs the lidar-only HL"):
        Runtime(stubs, Inputs.create(SPEC, cfg, clock), MemoryOutputs(clock), SPEC, cfg)


def test_run_says_which_hl_it_runs_and_why(
    bridge: zenoh.Session, port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--robot", "tb3-burger-jazzy", "--connect", f"tcp/127.0.0.1:{port}", "--ns", "b0"]
    assert run_cli.main([*argv, "--models", str(MODELS), "--duration", "0.3"]) == 0
    err = capsys.readouterr().err
    assert "HL hl-lidar (sensors.camera = false: no camera, so no PEW)" in err
    assert "models hl-lidar=hl_lidar.onnx, ll=ll.onnx" in err
    assert run_cli.main([*argv, "--models", str(_no_lidar_hl(tmp_path))]) == 1
    err = capsys.readouterr().err
    assert "models refused, nothing started: sensors.camera = false needs the lidar-only HL" in err

"""``pew-nav eval --through-runtime``: the evaluation's episodes through bridge + ONNX runtime
processes over loopback zenoh, with per-episode agreement against the in-process run.

The fast tests use freshly initialised (seeded) networks exported as ``pew-nav export`` does,
so they do not depend on whatever trained models are in ``models/``; the slow one measures the
agreement of the shipped models.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC as SPEC
from sim_bridge.bridge.kinematic_sim import KinematicSim
from sim_bridge.worlds.catalog import load_world
from training.envs.perception import RaycastRenderer
from training.eval_cli import main
from training.worlds.nav_worlds import NavWorld

MODELS = Path(__file__).resolve().parents[1] / "models"
# File name -> (role, net kwargs): what training.evaluation.evaluate.CHECKPOINTS names, tiny
# networks.
FRESH = {
    "pew_lite": ("pew", None),
    "ll": ("ll", {"hidden": 32}),
    "pew_hrl": ("hl", {"hidden": [32, 16]}),
    "hl_lidar": ("hl-lidar", {"hidden": [32, 16]}),
}


@pytest.fixture(scope="module")
def fresh_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Checkpoints (for the in-process run) and their ONNX exports (for the runtime)."""
    from export.manifest import write_manifest
    from export.pipeline import ExportOptions, export_network
    from training.nets.checkpoint import load_checkpoint, save_fresh_checkpoint
    from training.nets.pew import PewNetConfig

    root = tmp_path_factory.mktemp("models")
    done = []
    for name, (role, net) in FRESH.items():
        net = net or PewNetConfig.preset("tiny").to_dict()
        ckpt = save_fresh_checkpoint(root / f"{name}.pt", role, SPEC, net, seed=1)
        module, spec, state = load_checkpoint(ckpt)
        done.append(
            export_network(module, state, role=role, spec=spec, source=ckpt,
                           out_path=root / f"{name}.onnx", options=ExportOptions(samples=8))
        )  # fmt: skip
    write_manifest(root, done)
    return root


def test_kinematic_sim_moves_senses_and_renders_as_the_env() -> None:
    """The bridge's kinematic physics is the grid backend's, and its camera the env's."""
    world = load_world("test-a")
    nav = NavWorld(world, SPEC)
    start = np.array([5.0, 4.0, 0.3])
    with KinematicSim(world, SPEC) as sim:
        sim.reset(tuple(start))
        sim.set_wheel_speeds(3.0, 4.0)
        sim.step(SPEC.control.ll_period_s)
        pose = nav.backend.step_diff_drive(start[None], np.array([[3.0, 4.0]]), 0.1)[0]
        assert sim.pose() == tuple(pose)
        assert np.array_equal(sim.scan(), nav.backend.cast(pose))
        assert sim.in_collision() == bool(nav.backend.collides(pose[None, :2])[0])
        odom = sim.odometry()
        assert odom.wheel_left == 3.0 and odom.wheel_right == 4.0 and odom.stamp == 0.1
        renderer = RaycastRenderer([nav], SPEC)
        try:
            assert np.array_equal(sim.camera(), renderer(np.array([0]), pose[None])[0])
        finally:
            renderer.close()


def test_through_runtime_records_and_agreement(fresh_models: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "eval.json"
    rc = main(
        [
            "--methods", "pew-hrl,hl-lidar,dwa", "--worlds", "test-b", "--bins", "1-2",
            "--episodes", "2", "--episode-time", "6", "--models", str(fresh_models),
            "--through-runtime", "--compare", "--json", str(out),
        ]
    )  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "agreement pew-hrl:" in printed and "agreement hl-lidar:" in printed
    report = json.loads(out.read_text())
    assert report["config"]["through_runtime"] == {
        "physics": "kinematic",
        "decisions": "subgoal-end",
        "camera": "every-step",
    }
    assert {r["method"] for r in report["results"]} == {"pew-hrl", "hl-lidar", "dwa"}
    for row in report["results"]:
        assert row["n"] == 2 and len(row["episodes"]) == 2
        assert row["success_rate"] + row["collision_rate"] + row["timeout_rate"] == pytest.approx(1)
        assert 0 < row["mean_time_s"] <= 6.0 + 1e-6
    # The DWA runs the same function in-process and in the runtime, on the same observations:
    # under kinematic physics its episodes end the same way.
    assert report["agreement"]["dwa"]["agreement"] == 1.0
    assert report["counters"]["dwa"]["abandoned"] == 0 and report["counters"]["dwa"]["errors"] == 0
    for method in ("pew-hrl", "hl-lidar", "dwa"):
        a = report["agreement"][method]
        assert a["n"] == 2 and 0.0 <= a["agreement"] <= 1.0
        assert a["same"] + len(a["disagreements"]) == 2
        assert report["timing"][method]["episodes"] == 2
        # The bridge never had to step without the runtime's answer.
        assert report["counters"][method]["command_timeouts"] == 0
    assert len(report["in_process"]) == 3


def test_through_runtime_bad_arguments(fresh_models: Path, capsys) -> None:
    base = ["--worlds", "test-b", "--bins", "1-2", "--episodes", "1", "--models", str(fresh_models)]
    assert main(["--methods", "ddpg-flat", "--through-runtime", *base]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot run through the runtime" in err
    assert main(["--methods", "pew-hrl", "--compare", *base]) == 2
    assert "only apply with --through-runtime" in capsys.readouterr().err
    assert main(["--methods", "pew-hrl", "--camera", "spec", *base]) == 2
    assert "--camera only apply with --through-runtime" in capsys.readouterr().err
    # A model directory without the method's ONNX export.
    assert main(["--methods", "pew-hrl", "--through-runtime", *base[:-1], "/nonexistent"]) == 2
    assert "manifest.json" in capsys.readouterr().err


def test_stale_export_is_refused(fresh_models: Path, tmp_path: Path) -> None:
    """An ONNX file exported from another checkpoint than the .pt beside it: refused up front."""
    from training.evaluation.through_runtime import method_model_dir

    for f in fresh_models.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    (tmp_path / "ll.pt").write_bytes((tmp_path / "ll.pt").read_bytes() + b"\0")
    with pytest.raises(ValueError, match="exported from another checkpoint"):
        method_model_dir(tmp_path, "pew-hrl", tmp_path / "set")


@pytest.mark.slow
def test_shipped_models_agree_through_the_runtime(tmp_path: Path) -> None:
    """The issue's figure: >= 95% of 40 episodes end the same way both ways (kinematic)."""
    out = tmp_path / "eval.json"
    rc = main(
        [
            "--methods", "pew-hrl,hl-lidar", "--worlds", "test-a,test-b", "--bins", "2-5,5-8",
            "--episodes", "10", "--models", str(MODELS), "--through-runtime", "--compare",
            "--json", str(out),
        ]
    )  # fmt: skip
    assert rc == 0
    for method, a in json.loads(out.read_text())["agreement"].items():
        assert a["n"] == 40 and a["agreement"] >= 0.95, (method, a["disagreements"])


# ----------------------------------------------------------------------------------------------
# The runtime's sim-time decision semantics (stub models, fake clock)
# ----------------------------------------------------------------------------------------------


class _Stub:
    def __init__(self, **outputs: np.ndarray) -> None:
        self.outputs, self.calls = outputs, 0

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        self.calls += 1
        return self.outputs


class _Outputs:
    def __init__(self) -> None:
        self.sent: list[tuple[str, object]] = []

    def put(self, topic: str, msg: object) -> None:
        self.sent.append((topic, msg))

    def close(self) -> None:
        pass


def _decision_steps(decisions: str, lidar_only: bool = False) -> tuple[list[int], dict]:
    """Drive straight at 1 m/s towards a subgoal 0.5 m ahead; the steps that decided."""
    import dataclasses

    from pew_runtime.node.config import RuntimeConfig
    from pew_runtime.node.inputs import Inputs
    from pew_runtime.node.loops import FakeClock
    from pew_runtime.node.runtime import Runtime
    from pew_runtime.wire.types import Clock, GoalPose, Image, Odometry, Scan

    hl = _Stub(action=np.array([1]), q_values=np.zeros((1, 23), np.float32))  # (0.5, 0) ahead
    models = {"ll": _Stub(wheel_speeds=np.ones((1, 2), np.float32))}
    if lidar_only:
        models["hl-lidar"] = hl
    else:
        models |= {"hl": hl, "pew": _Stub(pew=np.zeros((1, 9, 5), np.float32))}
    cfg = RuntimeConfig()
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, enabled=True),
        navigation=dataclasses.replace(cfg.navigation, decisions=decisions),
    )
    clock = FakeClock()
    rt = Runtime(models, Inputs.create(SPEC, cfg, clock), _Outputs(), SPEC, cfg, clock=clock)
    rt.inputs.goal.offer(GoalPose(0.0, 4.0, 0.0))  # taken at the first step stamped after it
    steps = []
    for step in range(8):
        t = round(0.1 * (step + 1), 6)
        rt.inputs.clock.offer(Clock(t))
        rt.inputs.odom.offer(Odometry(t, 0.1 * step, 2.0, 0.0))
        if not lidar_only:
            rt.inputs.image.offer(Image(t, np.zeros((128, 128, 3), np.uint8)))
        rt.inputs.scan.offer(Scan.for_spec(t, np.full(SPEC.lidar.beams, 3.0, np.float32), SPEC))
        before = hl.calls
        assert rt.sim_step(wait_s=0.0)
        if hl.calls > before:
            steps.append(step)
    return steps, rt.snapshot()


def test_subgoal_end_decides_in_the_step_the_subgoal_is_reached() -> None:
    # Reached at x = 0.3 (0.2 m from the subgoal at 0.5, radius 0.25): step 3, then step 6.
    steps, snap = _decision_steps("subgoal-end")
    assert steps == [0, 3, 6] and snap["counts"]["errors"] == 0
    assert snap["counts"]["sim_image_unsynced"] == 0
    # On the 5 Hz schedule the HL only looks every 2nd step: one step (0.1 m) late.
    assert _decision_steps("schedule")[0] == [0, 4]


def test_hl_lidar_set_decides_without_pew_or_camera() -> None:
    steps, snap = _decision_steps("subgoal-end", lidar_only=True)
    assert steps == [0, 3, 6]
    assert snap["counts"]["hl_waiting_for_pew"] == 0 and snap["counts"]["errors"] == 0

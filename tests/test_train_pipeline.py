"""``pew-nav train pipeline``: stage order, resuming, failure reporting, and (slow) the whole
ci pipeline from nothing to exported, evaluated models."""

import json

import pytest

from export import train_pipeline
from export.train_pipeline import CHECKPOINT_NAMES, STAGES, run_pipeline
from pew_runtime.cli import main as pew_nav


@pytest.fixture
def fake_stages(monkeypatch, tmp_path):
    """Stage runners that record their argv and write the checkpoint a trainer would."""
    calls: list[str] = []
    fail: set[str] = set()

    def runner(stage):
        def run(argv):
            calls.append(stage)
            if stage in fail:
                return 3
            if stage in CHECKPOINT_NAMES:
                out = tmp_path / "out" / "runs" / stage
                out.mkdir(parents=True, exist_ok=True)
                (out / "checkpoint.pt").write_text(stage)
            return 0

        return run

    monkeypatch.setattr(train_pipeline, "_runner", runner)
    return calls, fail, tmp_path / "out"


def test_stages_run_in_order_and_a_rerun_resumes(fake_stages):
    calls, fail, out = fake_stages
    fail.add("hl-lidar")
    with pytest.raises(RuntimeError, match="stage hl-lidar failed \\(exit 3\\)"):
        run_pipeline("ci", out, echo=lambda *_: None)
    assert calls == list(STAGES[: STAGES.index("hl-lidar") + 1])
    assert (out / "checkpoints" / "ll.pt").read_text() == "ll"
    assert not (out / "stages" / "hl-lidar.json").exists()
    fail.clear()
    calls.clear()
    walls = run_pipeline("ci", out, echo=lambda *_: None)
    assert calls == list(STAGES[STAGES.index("hl-lidar") :])  # finished stages are skipped
    assert walls["pew-data"] == 0.0 and set(walls) == set(STAGES)
    marker = json.loads((out / "stages" / "export.json").read_text())
    assert marker["argv"][:2] == ["--checkpoints", str(out / "checkpoints")]


def test_only_runs_the_named_stages(fake_stages):
    calls, _, out = fake_stages
    run_pipeline("ci", out, only=("ll", "ddpg-flat"), echo=lambda *_: None)
    assert calls == ["ll", "ddpg-flat"]


def test_cli_refuses_unknown_stages(capsys):
    assert pew_nav(["train", "pipeline", "--only", "ll,warp-drive"]) == 2
    assert "unknown stage(s) warp-drive" in capsys.readouterr().err


@pytest.mark.slow
def test_ci_pipeline_end_to_end(tmp_path):
    out = tmp_path / "pipe"
    assert pew_nav(["train", "pipeline", "--preset", "ci", "--out", str(out)]) == 0
    manifest = json.loads((out / "models" / "manifest.json").read_text())
    assert {"ll", "hl", "hl-lidar", "pew"} <= {m["role"] for m in manifest["models"]}
    results = json.loads((out / "eval" / "results.json").read_text())
    assert {r["method"] for r in results["results"]} >= {"pew-hrl", "ddpg-flat"}
    # A second run finds every stage done and trains nothing.
    assert pew_nav(["train", "pipeline", "--preset", "ci", "--out", str(out)]) == 0

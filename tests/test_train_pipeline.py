"""``pew-nav train pipeline``: stage order, resuming, failure reporting, and (slow) the whole
ci pipeline from nothing to exported, evaluated models."""

import json
import time

import pytest

from export import train_pipeline
from export.train_pipeline import CHECKPOINT_NAMES, STAGES, run_pipeline, stage_totals
from pew_runtime.cli.dispatch import main as pew_nav


@pytest.fixture
def fake_stages(monkeypatch, tmp_path):
    """Stage runners that record their argv and write the checkpoint a trainer would."""
    calls: list[str] = []
    fail: set[str] = set()
    during: dict = {}  # stage -> callable run while the stage "trains"

    def runner(stage):
        def run(argv):
            calls.append(stage)
            if stage in during:
                during[stage]()
            if stage in fail:
                return 3
            if stage in CHECKPOINT_NAMES:
                out = tmp_path / "out" / "runs" / stage
                out.mkdir(parents=True, exist_ok=True)
                (out / "checkpoint.pt").write_text(stage)
            return 0

        return run

    monkeypatch.setattr(train_pipeline, "_runner", runner)
    return calls, fail, tmp_path / "out", during


def test_stages_run_in_order_and_a_rerun_resumes(fake_stages):
    calls, fail, out, _ = fake_stages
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


def test_a_stages_wall_time_is_summed_over_its_attempts(fake_stages, monkeypatch):
    _, fail, out, during = fake_stages
    monkeypatch.setattr(train_pipeline, "HEARTBEAT_S", 0.02)
    stages = out / "stages"
    seen = []
    # While a stage runs, its elapsed time is on disk (what survives a SIGKILL).
    during["pew"] = lambda: (
        time.sleep(0.15),  # real time: the wall time the stage's record must show
        seen.append(json.loads((stages / "pew.partial.json").read_text())),
    )
    fail.add("pew")
    with pytest.raises(RuntimeError, match="stage pew failed"):
        run_pipeline("ci", out, echo=lambda *_: None)
    assert seen[0]["attempts"] == 1 and seen[0]["wall_s"] >= 0.1
    first = json.loads((stages / "pew.partial.json").read_text())
    assert first["attempts"] == 1 and first["wall_s"] >= seen[0]["wall_s"]
    # A killed process leaves only the partial record: fake an earlier hour-long attempt.
    (stages / "pew.partial.json").write_text(json.dumps({"wall_s": 3600.0, "attempts": 2}))
    fail.clear()
    lines = []
    walls = run_pipeline("ci", out, echo=lines.append)
    marker = json.loads((stages / "pew.json").read_text())
    assert marker["attempts"] == 3 and 3600.15 <= marker["wall_s"] < 3601.0
    assert walls["pew"] < 1.0  # this run's own share
    assert not (stages / "pew.partial.json").exists()
    totals = stage_totals(out)
    assert list(totals) == list(STAGES) and totals["pew"] == marker["wall_s"]
    assert any("all stages, all runs: 3600 s" in line for line in lines), lines[-1]


def test_only_runs_the_named_stages(fake_stages):
    calls, _, out, _ = fake_stages
    run_pipeline("ci", out, only=("ll", "ddpg-flat"), echo=lambda *_: None)
    assert calls == ["ll", "ddpg-flat"]


@pytest.mark.parametrize("preset", sorted(train_pipeline.PRESETS))
def test_every_training_stage_is_a_valid_train_command(preset, tmp_path):
    """Each stage's argv parses with `pew-nav train`'s own parser, so a renamed option fails here
    rather than hours into a pipeline; the default preset trains the HLs as shipped (the rule)."""
    from training.cli import _parser

    p = train_pipeline.PRESETS[preset]
    cmds = train_pipeline.stage_commands(p, tmp_path, seed=3)
    want = {"pew-data": p.data, "pew": p.pew, "ll": p.ll}
    want |= {m: p.hl for m in train_pipeline.HL_STAGES}
    want |= {m: p.flat for m in train_pipeline.FLAT_STAGES}
    for stage in STAGES[: STAGES.index("export")]:
        args = _parser().parse_args(cmds[stage])
        assert (args.what, args.preset) == (stage, want[stage])
        if stage in train_pipeline.HL_STAGES:
            assert args.no_turn_back is (preset == "default") and args.seed == 3
            assert args.ll == tmp_path / "checkpoints" / "ll.pt"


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

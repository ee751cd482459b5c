"""``pew-nav train ll-eval``: greedy LL rollouts on held-out worlds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.cli import main as train_main
from training.evaluation.ll_eval import evaluate_ll
from training.nets.checkpoint import build_network, save_checkpoint


def _straight_actor() -> torch.nn.Module:
    """Both wheels full forward whatever the input (zero output weights, a large bias)."""
    actor = build_network("ll", DEFAULT_SPEC, {"hidden": 16})
    last = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(5.0)
    return actor


def _save(path: Path, model: torch.nn.Module) -> Path:
    return save_checkpoint(
        path,
        role="ll",
        model=model,
        net={"hidden": 16, "obs_dim": DEFAULT_SPEC.ll_obs_dim},
        spec=DEFAULT_SPEC,
        config={},
        step=0,
        wall_s=0.0,
    )


def test_rates_add_up_and_a_blind_policy_collides(tmp_path: Path) -> None:
    ckpt = _save(tmp_path / "ll.pt", build_network("ll", DEFAULT_SPEC, {"hidden": 16}))
    report = evaluate_ll(ckpt, ("test-b",), episodes=24, progress=False)
    rates = report["success_rate"] + report["collision_rate"] + report["timeout_rate"]
    assert report["episodes"] == 24 and rates == pytest.approx(1.0)

    # Full speed ahead, blind: it only arrives when the subgoal happens to lie ahead, and it
    # drives into walls often in a furnished home within the 10 s limit.
    straight = _save(tmp_path / "straight.pt", _straight_actor())
    blind = evaluate_ll(straight, ("test-b",), episodes=48, progress=False)
    assert blind["collision_rate"] > 0.7, blind  # measured 0.96
    assert blind["success_rate"] < 0.3, blind  # measured 0.04


def test_cli_writes_json_and_rejects_a_missing_checkpoint(tmp_path: Path, capsys) -> None:
    ckpt = _save(tmp_path / "ll.pt", build_network("ll", DEFAULT_SPEC, {"hidden": 16}))
    out = tmp_path / "ll_eval.json"
    args = ["ll-eval", "--checkpoint", str(ckpt), "--worlds", "test-b", "--episodes", "8"]
    assert train_main([*args, "--json", str(out)]) == 0
    assert json.loads(out.read_text())["episodes"] == 8
    assert train_main(["ll-eval", "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "no LL checkpoint" in capsys.readouterr().err


def test_chained_subgoals_start_moving_and_are_counted_apart(capsys) -> None:
    shipped = Path(__file__).resolve().parents[1] / "models" / "ll.pt"
    rest = evaluate_ll(shipped, ("val-00",), episodes=48, progress=False)
    assert rest["moving_starts"]["episodes"] == 0
    chained = evaluate_ll(shipped, ("val-00",), episodes=48, progress=False, chain=1.0)
    moving = chained["moving_starts"]
    # Most of a good LL's subgoals are arrivals, so most later episodes start moving.
    assert moving["episodes"] >= 24, moving
    assert moving["episodes"] == moving["arrived"] + moving["collision"] + moving["timeout"]
    assert train_main(["ll-eval", "--chain", "1.5", "--episodes", "4"]) != 0
    assert "chain must be in [0, 1], got 1.5" in capsys.readouterr().err


def test_a_collision_margin_turns_near_misses_into_collisions(tmp_path: Path, capsys) -> None:
    """The same episodes, with a margin: a collision comes sooner or where there was none."""
    shipped = Path(__file__).resolve().parents[1] / "models" / "ll.pt"
    plain = evaluate_ll(shipped, ("val-00",), episodes=48, progress=False)
    wide = evaluate_ll(shipped, ("val-00",), episodes=48, progress=False, collision_margin_m=0.1)
    assert wide["collision_margin_m"] == 0.1 and plain["collision_margin_m"] == 0.0
    assert wide["collision_rate"] > plain["collision_rate"], (plain, wide)
    assert train_main(["ll-eval", "--collision-margin", "-1", "--episodes", "4"]) == 2
    assert "collision margin must be in [0, 0.5) m, got -1.0" in capsys.readouterr().err

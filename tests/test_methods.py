"""Every method trains by name on its 'ci' preset, and the evaluation harness runs them all on a
fixed episode set and writes the paper-shaped outputs."""

import json
import shutil

import numpy as np
import pytest
from train_helpers import TINY_PEW, make_checkpoint

from training.cli import main as train_main
from training.eval_cli import main as eval_main
from training.evaluation.evaluate import CHECKPOINTS

RESULT_KEYS = {
    "method",
    "world",
    "bin",
    "episodes",
    "success_rate",
    "success_ci95",
    "collision_rate",
    "timeout_rate",
    "spl",
    "sct",
    "n",
    "mean_path_length_m",
    "mean_time_s",
}
# HL methods also report their mean behaviour counts per episode.
HL_KEYS = {"mean_decisions", "mean_rotation_decisions", "mean_turn_reversals"}
HL_KEYS |= {"mean_abandoned_subgoals"}
# Every method whose episodes carry a trajectory reports how much it looped (and, where it timed
# out, its timeouts by cause).
LOOP_KEYS = {"mean_cell_revisits", "mean_backward_subgoals", "mean_time_since_best_s"}


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("methods")
    runs, models = root / "runs", root / "models"
    models.mkdir()
    assert train_main(["ll", "--preset", "ci", "--out", str(runs / "ll")]) == 0
    shutil.copy(runs / "ll" / "checkpoint.pt", models / "ll.pt")
    for method in ("pew-hrl", "hl-lidar", "ddpg-flat", "ddqn-discrete"):
        args = [method, "--preset", "ci", "--out", str(runs / method)]
        if method in ("pew-hrl", "hl-lidar"):
            args += ["--ll", str(models / "ll.pt"), "--pew-source", "labels"]
        assert train_main(args) == 0, method
        shutil.copy(runs / method / "checkpoint.pt", models / CHECKPOINTS[method]["policy"])
        assert (runs / method / "learning_curve.png").exists()
    return models


def test_hl_with_pew_model_needs_a_pew_checkpoint(models, tmp_path, capsys):
    rc = train_main(
        [
            "pew-hrl",
            "--preset",
            "ci",
            "--ll",
            str(models / "ll.pt"),
            "--pew",
            str(tmp_path / "missing.pt"),
            "--out",
            str(tmp_path / "r"),
        ]
    )
    assert rc == 2 and "no checkpoint" in capsys.readouterr().err


def test_eval_writes_tables_json_png_and_trajectories(models, tmp_path):
    out = tmp_path / "eval"
    rc = eval_main(
        [
            "--methods",
            "hl-lidar,ddpg-flat,ddqn-discrete",
            "--worlds",
            "test-b",
            "--bins",
            "2-5",
            "--episodes",
            "2",
            "--seed",
            "3",
            "--models",
            str(models),
            "--episode-time",
            "6",
            "--json",
            str(out / "r.json"),
            "--md",
            str(out / "r.md"),
            "--png",
            str(out / "r.png"),
            "--trajectories",
            str(out / "traj"),
        ]
    )
    assert rc == 0
    report = json.loads((out / "r.json").read_text())
    assert len(report["results"]) == 3
    for row in report["results"]:
        hl = HL_KEYS if row["method"] == "hl-lidar" else set()
        assert set(row) - {"timeout_causes"} == RESULT_KEYS | LOOP_KEYS | hl
        assert len(row["episodes"]) == row["n"] == 2
        assert abs(row["success_rate"] + row["collision_rate"] + row["timeout_rate"] - 1) < 1e-9
        lo, hi = row["success_ci95"]
        assert 0 <= lo <= row["success_rate"] <= hi <= 1
    assert "| test-b | 2-5 m |" in (out / "r.md").read_text()
    assert (out / "r.png").stat().st_size > 5000 and list((out / "traj").glob("*.png"))


def test_eval_same_seed_same_episodes(models, tmp_path):
    runs = []
    for k in range(2):
        path = tmp_path / f"{k}.json"
        assert (
            eval_main(
                [
                    "--methods",
                    "ddqn-discrete",
                    "--worlds",
                    "test-b",
                    "--bins",
                    "2-5",
                    "--episodes",
                    "3",
                    "--seed",
                    "7",
                    "--models",
                    str(models),
                    "--episode-time",
                    "4",
                    "--json",
                    str(path),
                ]
            )
            == 0
        )
        runs.append(json.loads(path.read_text())["results"])
    assert runs[0] == runs[1]


def test_eval_rejects_bad_arguments(models, capsys):
    assert eval_main(["--methods", "nope", "--models", str(models)]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert eval_main(["--bins", "5-2", "--models", str(models)]) == 2
    assert "bad distance bin" in capsys.readouterr().err
    assert eval_main(["--methods", "hl-lidar-rgb", "--models", str(models)]) == 2
    assert "needs" in capsys.readouterr().err
    assert eval_main(["--draw-count", "0", "--models", str(models)]) == 2
    assert "--draw-count must be positive" in capsys.readouterr().err


def test_runs_merge_into_the_report_of_one_run(models, tmp_path):
    """Methods evaluated in separate processes merge into exactly the one-run report."""
    from training.evaluation.report import markdown_tables, merge_reports

    def run(methods: str, name: str, seed: str = "5", worlds: str = "test-b") -> dict:
        path = tmp_path / f"{name}.json"
        args = ["--methods", methods, "--worlds", worlds, "--bins", "2-5", "--episodes", "2"]
        args += ["--seed", seed, "--models", str(models), "--episode-time", "4"]
        assert eval_main([*args, "--json", str(path)]) == 0
        return json.loads(path.read_text())

    both = run("hl-lidar,ddqn-discrete", "both")
    merged = merge_reports([run("hl-lidar", "a"), run("ddqn-discrete", "b")])
    assert merged["results"] == both["results"]
    assert merged["config"]["methods"] == ["hl-lidar", "ddqn-discrete"]
    assert "### Table II (ablations)" not in markdown_tables(merged)  # one ablation only
    with pytest.raises(ValueError, match="seed"):
        merge_reports([both, run("ddpg-flat", "c", seed="6")])
    # The same through the CLI, which writes the merged report.
    out = tmp_path / "merged.json"
    merge_arg = f"{tmp_path / 'a.json'},{tmp_path / 'b.json'}"
    assert (
        eval_main(["--merge", merge_arg, "--json", str(out), "--md", str(tmp_path / "m.md")]) == 0
    )
    assert json.loads(out.read_text())["results"] == both["results"]
    assert eval_main(["--merge", str(tmp_path / "none.json")]) == 2
    with pytest.raises(ValueError, match="more than one run"):
        merge_reports([both, both])
    # Worlds split over runs merge too: episodes are keyed by world identity, not position.
    whole = run("ddqn-discrete", "w", worlds="test-b,seed-1234")
    parts = [run("ddqn-discrete", "w1"), run("ddqn-discrete", "w2", worlds="seed-1234")]
    merged = merge_reports(parts)
    assert merged["results"] == whole["results"]
    assert merged["config"]["worlds"] == ["test-b", "seed-1234"]


@pytest.mark.parametrize(("method", "role"), [("pew-hrl", "hl"), ("hl-lidar-rgb", "hl-lidar-rgb")])
def test_hl_from_exported_perception_keeps_its_role(models, tmp_path, method, role):
    """HL training may read PEW (or RGB features) from the exported ONNX model; the policy
    checkpoint must still carry the HL role (a regression: it once took the perception's)."""

    from export.cli import main as export_main
    from training.nets.checkpoint import load_checkpoint

    make_checkpoint(tmp_path / "pew", "pew", TINY_PEW)
    feats = "always" if method == "hl-lidar-rgb" else "never"
    args = ["--checkpoints", str(tmp_path / "pew"), "--out", str(tmp_path / "onnx")]
    assert export_main([*args, "--rgb-features", feats, "--no-simplify"]) == 0
    onnx = tmp_path / "onnx" / ("pew.rgb-features.onnx" if feats == "always" else "pew.onnx")
    run = tmp_path / "run"
    args = [method, "--preset", "ci", "--ll", str(models / "ll.pt"), "--pew", str(onnx)]
    assert train_main([*args, "--out", str(run)]) == 0
    _, _, state = load_checkpoint(run / "checkpoint.pt")
    assert state["role"] == role and state["config"]["role"] == role


def test_a_checkpoint_whose_network_mismatches_its_role_is_refused(models, tmp_path):
    import torch

    from training.nets.checkpoint import load_checkpoint

    state = torch.load(models / "hl_lidar.pt", weights_only=True)
    state["role"] = "pew"
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not match its role 'pew'"):
        load_checkpoint(tmp_path / "bad.pt")


def test_no_turn_back_leaves_no_turn_reversals(models, tmp_path):
    """The ci HL, greedy, reverses its turns; with --no-turn-back it never does, and the report
    says the rule was on."""
    counts = {}
    for flag in ((), ("--no-turn-back",)):
        path = tmp_path / f"r{len(flag)}.json"
        argv = ["--methods", "hl-lidar", "--worlds", "test-b", "--bins", "2-5", "--episodes", "6"]
        argv += ["--models", str(models), "--episode-time", "30", "--json", str(path), *flag]
        assert eval_main(argv) == 0
        report = json.loads(path.read_text())
        eps = [e for r in report["results"] for e in r["episodes"]]
        counts[bool(flag)] = sum(e["turn_reversals"] for e in eps)
        assert report["config"].get("no_turn_back", False) is bool(flag)
    assert counts[True] == 0
    assert counts[False] > 0, "the untrained ci HL should reverse some turns without the rule"


def test_visit_memory_changes_the_choices_and_is_reported(models, tmp_path, capsys):
    """--visit-memory lowers the Q of visited places: the same episodes go otherwise, the report
    says the weight, and it is refused where it cannot run (through the runtime)."""
    argv = ["--methods", "hl-lidar", "--worlds", "test-b", "--bins", "2-5", "--episodes", "6"]
    argv += ["--models", str(models), "--episode-time", "30"]
    paths = {}
    for weight in ("0", "2"):
        paths[weight] = tmp_path / f"w{weight}.json"
        assert eval_main([*argv, "--json", str(paths[weight]), "--visit-memory", weight]) == 0
    plain, memory = (json.loads(paths[w].read_text()) for w in ("0", "2"))
    assert "visit_memory" not in plain["config"] and memory["config"]["visit_memory"] == 2.0
    paths = [[e["path_length_m"] for e in rep["results"][0]["episodes"]] for rep in (plain, memory)]
    assert paths[0] != paths[1]
    assert eval_main([*argv, "--visit-memory", "1", "--through-runtime"]) != 0
    assert "in-process only" in capsys.readouterr().err


def test_shielded_methods_are_rows_beside_the_paper_methods(models, tmp_path, capsys):
    """``METHOD+shield`` is METHOD with the safety layer, as a row of its own: the same episodes
    as ``--shield`` gives METHOD, beside the unshielded row; a method with no wheel commands to
    check (DQN) has no shielded row."""
    argv = ["--worlds", "test-b", "--bins", "2-5", "--episodes", "6", "--models", str(models)]
    argv += ["--episode-time", "30"]
    rows, shield_flag = tmp_path / "rows.json", tmp_path / "flag.json"
    methods = "hl-lidar,hl-lidar+shield,ddpg-flat+shield"
    assert eval_main([*argv, "--methods", methods, "--json", str(rows)]) == 0
    assert (
        eval_main(
            [*argv, "--methods", "hl-lidar,ddpg-flat", "--shield", "--json", str(shield_flag)]
        )
        == 0
    )
    by_name = {r["method"]: r for r in json.loads(rows.read_text())["results"]}
    flagged = {r["method"]: r for r in json.loads(shield_flag.read_text())["results"]}
    assert set(by_name) == {"hl-lidar", "hl-lidar+shield", "ddpg-flat+shield"}
    for name, base in (("hl-lidar+shield", "hl-lidar"), ("ddpg-flat+shield", "ddpg-flat")):
        got = [(e["outcome"], e["path_length_m"]) for e in by_name[name]["episodes"]]
        want = [(e["outcome"], e["path_length_m"]) for e in flagged[base]["episodes"]]
        assert [o for o, _ in got] == [o for o, _ in want]
        np.testing.assert_allclose([p for _, p in got], [p for _, p in want], atol=1e-9)
    assert eval_main([*argv, "--methods", "ddqn-discrete+shield"]) != 0
    assert "unknown method(s) ddqn-discrete+shield" in capsys.readouterr().err


def test_a_collision_margin_ends_near_misses_as_collisions(models, tmp_path, capsys):
    """--collision-margin counts a robot that far from an occupied cell as collided, on the same
    episodes, for HL and flat methods alike; a negative margin is refused."""
    collisions = {}
    for margin in ("0", "0.3"):
        path = tmp_path / f"m{margin}.json"
        argv = ["--methods", "hl-lidar,ddpg-flat", "--worlds", "test-b", "--bins", "2-5"]
        argv += ["--episodes", "6", "--models", str(models), "--episode-time", "30"]
        assert eval_main([*argv, "--json", str(path), "--collision-margin", margin]) == 0
        report = json.loads(path.read_text())
        assert report["config"].get("collision_margin_m", 0.0) == float(margin)
        for r in report["results"]:
            collisions[r["method"], margin] = sum(
                e["outcome"] == "collision" for e in r["episodes"]
            )
    for method in ("hl-lidar", "ddpg-flat"):
        assert collisions[method, "0.3"] > collisions[method, "0"], collisions
    assert eval_main(["--methods", "hl-lidar", "--collision-margin", "-0.01"]) == 2
    assert "collision margin must be in [0, 0.5) m" in capsys.readouterr().err


def test_robot_actuation_moves_the_same_episodes_differently(models, tmp_path, capsys):
    """--actuation robot draws acceleration limits, wheel gains and delay per episode: the
    same episodes and policies drive other paths, HL and flat methods alike, and the report
    says so; ideal is the default's run exactly."""
    paths = {}
    for act in ("default", "ideal", "robot"):
        path = tmp_path / f"{act}.json"
        argv = ["--methods", "hl-lidar,ddpg-flat", "--worlds", "test-b", "--bins", "2-5"]
        argv += ["--episodes", "4", "--models", str(models), "--episode-time", "20"]
        argv += [] if act == "default" else ["--actuation", act]
        assert eval_main([*argv, "--json", str(path)]) == 0
        report = json.loads(path.read_text())
        assert report["config"].get("actuation", "ideal") == (
            "robot" if act == "robot" else "ideal"
        )
        for r in report["results"]:
            paths[r["method"], act] = [e["path_length_m"] for e in r["episodes"]]
    for method in ("hl-lidar", "ddpg-flat"):
        assert paths[method, "ideal"] == paths[method, "default"]
        assert paths[method, "robot"] != paths[method, "ideal"], method
    assert eval_main(["--methods", "hl-lidar", "--actuation", "wobbly"]) == 2
    assert "invalid choice: 'wobbly'" in capsys.readouterr().err


def test_turn_back_mask_forbids_only_the_opposite_turn_after_a_turn():
    from pew_runtime.contract.navigation import turn_back_mask
    from pew_runtime.contract.spec import DEFAULT_SPEC as spec

    n_grid = spec.subgoals.n_grid
    signs = np.sign(spec.subgoals.rotation_angles())
    mask = turn_back_mask(np.array([-1, 0, n_grid, n_grid + 1]), spec)
    assert mask[:2].all()  # first decision, or after a grid subgoal: anything goes
    for row, sign in ((2, signs[0]), (3, signs[1])):
        assert mask[row, :n_grid].all()
        assert (mask[row, n_grid:] == (signs != -sign)).all()


def test_an_hl_trained_with_no_turn_back_turns_the_rule_on_in_the_runtime(models, tmp_path):
    """The rule travels checkpoint -> ONNX metadata -> runtime: an HL trained with
    --no-turn-back runs with it unless the config says otherwise; one trained without does not."""
    import dataclasses
    import types

    from export.cli import main as export_main
    from pew_runtime.contract.models import load_model
    from pew_runtime.contract.spec import DEFAULT_SPEC
    from pew_runtime.node.config import RuntimeConfig
    from pew_runtime.node.inputs import Inputs
    from pew_runtime.node.loops import FakeClock
    from pew_runtime.node.runtime import Runtime

    run, ckpts = tmp_path / "run", tmp_path / "ckpts"
    args = ["hl-lidar", "--preset", "ci", "--ll", str(models / "ll.pt"), "--pew-source", "labels"]
    assert train_main([*args, "--no-turn-back", "--out", str(run)]) == 0
    ckpts.mkdir()
    shutil.copy(run / "checkpoint.pt", ckpts / "hl_lidar.pt")
    shutil.copy(models / "hl_lidar.pt", ckpts / "hl_lidar_plain.pt")
    out = tmp_path / "onnx"
    assert export_main(["--checkpoints", str(ckpts), "--out", str(out)]) == 0

    def runtime_rule(onnx_name: str, configured: bool | None) -> tuple[bool, str]:
        hl = load_model(out / onnx_name, "hl-lidar", DEFAULT_SPEC)
        cfg = RuntimeConfig()
        cfg = dataclasses.replace(
            cfg, navigation=dataclasses.replace(cfg.navigation, no_turn_back=configured)
        )
        clock = FakeClock()
        sink = types.SimpleNamespace(put=lambda *_: None, close=list)
        ll = types.SimpleNamespace(run=lambda **_: {})
        inputs = Inputs.create(DEFAULT_SPEC, cfg, clock)
        rt = Runtime({"hl-lidar": hl, "ll": ll}, inputs, sink, DEFAULT_SPEC, cfg, clock=clock)
        return rt.no_turn_back, rt.turn_back_reason

    assert runtime_rule("hl_lidar.onnx", None) == (True, "on (the HL was trained with it)")
    on, why = runtime_rule("hl_lidar.onnx", False)
    assert not on and "never trained" in why
    assert runtime_rule("hl_lidar_plain.onnx", None) == (False, "off")
    assert runtime_rule("hl_lidar_plain.onnx", True)[0] is True


def test_double_dqn_for_the_hl_is_recorded_in_the_checkpoint(models, tmp_path):
    from training.nets.checkpoint import load_checkpoint

    run = tmp_path / "run"
    args = ["hl-lidar", "--preset", "ci", "--ll", str(models / "ll.pt"), "--pew-source", "labels"]
    assert train_main([*args, "--double-dqn", "--out", str(run)]) == 0
    _, _, state = load_checkpoint(run / "checkpoint.pt")
    assert state["config"]["double"] is True and state["config"]["no_turn_back"] is False


def test_an_hl_trained_with_the_shield_drives_the_shielded_ll_and_records_it(models, tmp_path):
    from pew_runtime.contract.spec import DEFAULT_SPEC
    from training.methods import actor_policy, build_hl_env, shielded_policy
    from training.nets.checkpoint import load_checkpoint

    run = tmp_path / "run"
    args = ["hl-lidar", "--preset", "ci", "--ll", str(models / "ll.pt"), "--pew-source", "labels"]
    assert train_main([*args, "--shield", "--out", str(run)]) == 0
    _, _, state = load_checkpoint(run / "checkpoint.pt")
    assert state["config"]["shield"] is True
    # The env's LL is the raw actor behind DWA's check, as navigation.shield runs it.
    rng = np.random.default_rng(0)
    nb, top = DEFAULT_SPEC.lidar.policy_beams, DEFAULT_SPEC.robot.max_wheel_speed
    beams, dist, bearing = (
        rng.uniform(0.02, 1, (64, nb)),
        rng.uniform(0.3, 2.5, 64),
        rng.uniform(-3, 3, 64),
    )
    wheels = rng.uniform(-top, top, (64, 2))
    obs = np.column_stack([beams, dist, bearing, wheels]).astype(np.float32)
    raw = actor_policy(models / "ll.pt")
    shielded = build_hl_env("hl-lidar", "ci", models / "ll.pt", None, shield=True).ll_policy
    plain = build_hl_env("hl-lidar", "ci", models / "ll.pt", None).ll_policy
    # unshielded, training runs the compiled LL (and the env its compiled loop)
    np.testing.assert_array_equal(plain(obs), actor_policy(models / "ll.pt", compiled=True)(obs))
    np.testing.assert_allclose(plain(obs), raw(obs), atol=1e-5)
    np.testing.assert_array_equal(shielded(obs), shielded_policy(raw, DEFAULT_SPEC, {})(obs))
    assert (np.abs(shielded(obs) - np.clip(raw(obs), -1, 1)) > 1e-6).any()


def test_a_flat_baselines_reward_override_trains_is_recorded_and_binds_the_run(
    models, tmp_path, capsys
):
    """``--reward`` reaches the env the baseline trains in, the checkpoint records it, and the
    run refuses to resume on another reward (a mixed reward would be no measurement)."""
    from training.envs.flat import parse_reward
    from training.methods import _flat_env
    from training.nets.checkpoint import load_checkpoint, same_reward

    env = _flat_env("ci", "continuous", reward=parse_reward("collision=-20,progress=5"))
    try:
        assert (env.cfg.r_arrive, env.cfg.r_collision, env.cfg.c_d) == (20.0, -20.0, 5.0)
    finally:
        env.close()
    run = tmp_path / "run"
    args = ["ddpg-flat", "--preset", "ci", "--out", str(run)]
    assert train_main([*args, "--reward", "collision=-20"]) == 0
    _, _, state = load_checkpoint(run / "checkpoint.pt")
    assert state["reward"] == {"r_arrive": 20.0, "r_collision": -20.0, "c_d": 10.0, "r_step": 0.0}
    capsys.readouterr()
    assert train_main(args) == 2  # the preset's -3 is another reward
    assert "was trained with the reward" in capsys.readouterr().err
    assert train_main([*args, "--reward", "collision=-20"]) == 0  # the same one resumes
    assert load_checkpoint(run / "checkpoint.pt")[2]["reward"]["r_collision"] == -20.0
    # one written before a constant existed resumes: only the constants both name must agree
    assert same_reward(run, {"r_arrive": 20.0}, {"r_arrive": 20.0, "r_step": -0.1}) == {
        "r_arrive": 20.0,
        "r_step": -0.1,
    }
    # the shipped-style default records eq. 7's constants; an HL its own (eq. 6's overtime too)
    hl = load_checkpoint(models / CHECKPOINTS["hl-lidar"]["policy"])[2]["reward"]
    assert hl["r_arrive"] == 20.0 and "r_overtime" in hl


@pytest.mark.parametrize(
    "text, message",
    [
        ("colision=-3", "KEY one of arrive, collision, progress, step"),
        ("step=0.1", "step <= 0"),
        ("arrive", "KEY one of"),
        ("arrive=lots", "is not a number"),
        ("arrive=nan", "finite"),
        ("collision=3", "collision <= 0"),
        ("arrive=0", "arrive must be > 0"),
        ("progress=-1", "progress >= 0"),
        (" , ", "empty reward"),
    ],
)
def test_a_bad_reward_override_is_refused_with_the_reason(text, message, capsys):
    assert train_main(["ddpg-flat", "--preset", "ci", "--reward", text]) == 2
    assert message in capsys.readouterr().err

"""Ray paths on a local cluster the tests start: bound to 127.0.0.1, no dashboard, usage stats
off, a small object store, shut down at the end; one cluster for the whole module, since each
start costs seconds."""

import functools
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import toy_tasks  # the toy tasks

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.cli import main as train_cli
from training.cluster import session as ray_cluster
from training.cluster.collect import CollectConfig, CollectStats, train_on_ray
from training.nets.checkpoint import load_checkpoint
from training.pew.data import DATA_PRESETS, PewDataConfig, generate
from training.pew.dataset import read_manifest
from training.rl.ddpg import DDPGConfig, DDPGLearner

MODELS = Path(__file__).resolve().parents[1] / "models"  # the shipped models

# The [cluster] extra ([all] has it, so CI runs these). Not imported here: the cluster module
# sets Ray's environment before Ray is first imported.
pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="needs pew-nav[cluster]"
)


@pytest.fixture(scope="module")
def ray_local():
    ray = ray_cluster.start_local(num_cpus=2)
    # The toy envs live in a test module the workers cannot import: ship them by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules["toy_tasks"])
    yield ray
    ray.shutdown()


def test_the_local_cluster_is_loopback_only(ray_local):
    nodes = ray_local.nodes()
    assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
    assert ray_local.get_runtime_context().gcs_address.startswith("127.0.0.1:")


def test_pew_data_on_ray_is_byte_identical_and_resumes(ray_local, tmp_path):
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    generate(PewDataConfig(out=str(local), **DATA_PRESETS["ci"]), progress=False)
    args = ["pew-data", "--preset", "ci", "--out", str(on_ray), "--ray", "--workers", "2"]
    assert train_cli(args) == 0
    shards = [s["file"] for s in read_manifest(local)["shards"]]
    assert [s["file"] for s in read_manifest(on_ray)["shards"]] == shards and len(shards) == 5
    for name in shards:
        assert (local / name).read_bytes() == (on_ray / name).read_bytes(), name
    manifests = [json.loads((d / "manifest.json").read_text()) for d in (local, on_ray)]
    for m in manifests:
        m["config"].pop("out")
    assert manifests[0] == manifests[1]
    # Resumable as locally: a lost shard is made again, byte-identical; the others are kept.
    kept = {n: (on_ray / n).stat().st_mtime_ns for n in shards[1:]}
    (on_ray / shards[0]).unlink()
    assert train_cli(args) == 0
    assert (on_ray / shards[0]).read_bytes() == (local / shards[0]).read_bytes()
    assert {n: (on_ray / n).stat().st_mtime_ns for n in shards[1:]} == kept


def test_an_unreachable_cluster_is_one_line_and_exit_2(ray_local, tmp_path, capsys):
    out = str(tmp_path / "x")
    assert train_cli(["ll", "--preset", "ci", "--out", out, "--ray", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "pew-nav train ll: cannot reach the Ray cluster at 127.0.0.1:1: Connection refused"
    ]
    assert train_cli(["ll", "--preset", "ci", "--workers", "3"]) == 2
    assert "only with --ray" in capsys.readouterr().err


def _reach_target(out: str) -> tuple[torch.nn.Module, CollectStats]:
    cfg = DDPGConfig(
        out=out,
        total_steps=4000,
        hidden=64,
        learning_starts=400,
        batch_size=64,
        buffer_size=5000,
        updates_per_env_step=0.5,
        exploration_noise=0.3,
        actor_lr=1e-3,
        critic_lr=1e-3,
        save_every=10**9,
    )
    stats = CollectStats()
    ckpt = train_on_ray(
        "ddpg",
        functools.partial(toy_tasks.ReachTarget, 8),
        lambda info: DDPGLearner(cfg, DEFAULT_SPEC, torch.ones(2), info["obs_dim"]),
        CollectConfig(workers=2, sync_every=20),
        progress=False,
        stats=stats,
    )
    return load_checkpoint(ckpt)[0], stats


def test_ddpg_learns_through_two_rollout_actors_reproducibly(ray_local, tmp_path):
    actor, stats = _reach_target(str(tmp_path / "a"))
    # 0.5 updates per transition, counted from step 0 (as the local trainer does)
    assert stats.transitions == 4000 and stats.updates == 2000
    assert stats.syncs > 50  # weights went out to the actors, every ~20 updates
    x = torch.rand(500, 2, generator=torch.Generator().manual_seed(0)) * 1.6 - 0.8
    with torch.no_grad():
        err = (actor(x) - x).abs().mean().item()
    # An untrained actor is off by ~0.4 on average; the optimum is 0 (as test_algorithms).
    assert err < 0.12, f"actor error {err:.3f}"
    again, _ = _reach_target(str(tmp_path / "b"))
    for (name, a), b in zip(actor.state_dict().items(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_a_trainer_collects_with_ray_actors_from_the_cli(ray_local, tmp_path):
    out = tmp_path / "hl"
    args = ["hl-lidar", "--preset", "ci", "--out", str(out), "--ray", "--workers", "2"]
    assert train_cli([*args, "--sync-every", "8"]) == 0
    _, _, state = load_checkpoint(out / "checkpoint.pt")
    assert state["role"] == "hl-lidar" and state["step"] == 64
    assert state["train_state"]["updates"] == 32  # 64 * 0.5
    buffer = state["train_state"]["buffer"]
    assert len(buffer["rewards"]) == 64 and np.isfinite(buffer["obs"]).all()
    # Both actors' envs contributed: their episode streams differ.
    first, second = buffer["obs"][:4], buffer["obs"][4:8]
    assert not np.array_equal(first, second)


def test_the_turn_back_rule_holds_on_ray_actors(ray_local, tmp_path):
    """--no-turn-back with --ray: each actor acts with the learner's exploring policy on its
    own env, so no stored decision turns right back after a turn."""
    from pew_runtime.contract.navigation import turn_back_mask

    out = tmp_path / "hl"
    args = ["hl-lidar", "--preset", "ci", "--out", str(out), "--ray", "--workers", "2"]
    assert train_cli([*args, "--no-turn-back"]) == 0
    _, _, state = load_checkpoint(out / "checkpoint.pt")
    assert state["config"]["no_turn_back"] is True
    buffer = state["train_state"]["buffer"]
    obs, next_obs, actions = (buffer[k].numpy() for k in ("obs", "next_obs", "actions"))
    # A decision's successor in its episode is the one that starts where it ended.
    pairs = [(i, j) for i in range(len(obs)) for j in np.flatnonzero((obs == next_obs[i]).all(1))]
    first, then = (np.array(side) for side in zip(*pairs, strict=True))
    assert (actions[first] >= DEFAULT_SPEC.subgoals.n_grid).sum() > 10  # turns to follow
    assert turn_back_mask(actions[first], DEFAULT_SPEC)[np.arange(len(pairs)), actions[then]].all()


def test_eval_on_ray_writes_the_report_of_a_local_run(ray_local, tmp_path, capsys):
    """Cells fan out as tasks on two workers; the merged report is the local run's, byte for
    byte: the same per-episode records and outcomes."""
    from training.eval_cli import main as eval_cli

    args = ["--methods", "hl-lidar,ddpg-flat", "--worlds", "test-b", "--bins", "2-5"]
    args += ["--episodes", "2", "--models", str(MODELS)]
    assert eval_cli([*args, "--json", str(tmp_path / "local.json")]) == 0
    assert eval_cli([*args, "--json", str(tmp_path / "ray.json"), "--ray", "--workers", "2"]) == 0
    local, on_ray = (json.loads((tmp_path / f).read_text()) for f in ("local.json", "ray.json"))
    assert len(on_ray["results"]) == 2
    assert all(len(row["episodes"]) == 2 for row in on_ray["results"])
    assert (tmp_path / "ray.json").read_bytes() == (tmp_path / "local.json").read_bytes()
    assert on_ray == local
    capsys.readouterr()
    assert eval_cli([*args, "--workers", "2"]) == 2
    assert "--workers only applies with --ray" in capsys.readouterr().err


def test_a_ray_run_resumes_from_its_checkpoint(ray_local, tmp_path):
    def run(total: int) -> dict:
        cfg = DDPGConfig(
            out=str(tmp_path),
            total_steps=total,
            hidden=16,
            learning_starts=200,
            batch_size=32,
            buffer_size=5000,
            save_every=10**9,
        )
        train_on_ray(
            "ddpg",
            functools.partial(toy_tasks.ReachTarget, 8),
            lambda info: DDPGLearner(cfg, DEFAULT_SPEC, torch.ones(2), info["obs_dim"]),
            CollectConfig(workers=1, sync_every=10),
            progress=False,
        )
        return load_checkpoint(tmp_path / "checkpoint.pt")[2]

    first = run(400)
    assert first["step"] == 400 and first["train_state"]["updates"] == 100
    resumed = run(800)  # a larger budget continues from step 400, buffer kept
    assert resumed["step"] == 800 and resumed["train_state"]["updates"] == 200
    buffer = resumed["train_state"]["buffer"]
    assert len(buffer["rewards"]) == 800
    np.testing.assert_array_equal(buffer["obs"][:400], first["train_state"]["buffer"]["obs"])


def test_the_by_hand_token_steps_work_as_documented(tmp_path):
    """docs/cluster.md's token steps with the pinned Ray, without starting any node (a head
    node's ports are not loopback-only): `ray get-auth-token --generate` makes
    ~/.ray/auth_token (owner-only), and a driver or node given RAY_AUTH_TOKEN_PATH to a copy
    reads the same token."""
    import os
    import subprocess

    ray_cli = Path(sys.executable).with_name("ray")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env["HOME"] = str(tmp_path / "head")
    made = subprocess.run(
        [str(ray_cli), "get-auth-token", "--generate"], env=env, capture_output=True, text=True
    )
    assert made.returncode == 0, made.stderr
    token_file = tmp_path / "head" / ".ray" / "auth_token"
    assert token_file.read_text().strip() == made.stdout.strip() != ""
    assert token_file.stat().st_mode & 0o077 == 0
    copy = tmp_path / "driver_token"
    copy.write_text(token_file.read_text())
    env["HOME"] = str(tmp_path / "driver")  # no ~/.ray here: only the variable names it
    read = subprocess.run(
        [str(ray_cli), "get-auth-token"],
        env={**env, "RAY_AUTH_TOKEN_PATH": str(copy)},
        capture_output=True,
        text=True,
    )
    assert read.returncode == 0 and read.stdout.strip() == made.stdout.strip(), read.stderr
    missing = subprocess.run(
        [str(ray_cli), "get-auth-token"], env=env, capture_output=True, text=True
    )
    assert missing.returncode != 0 and "No authentication token found" in missing.stderr


def test_a_driver_without_the_token_gets_one_line(monkeypatch):
    """Ray 2.61 refuses a driver with no token before connecting (AuthenticationError); the
    command says so in one line naming Ray's fix, as for an unreachable address."""
    ray = ray_cluster.import_ray(local=False)
    from ray.exceptions import AuthenticationError

    # Ray 2.61's message for a client with no token (its TOKEN_AUTH_ERROR_MESSAGE)
    refused = (
        "Token authentication is enabled on this client, but it has no token or the cluster "
        "has token authentication disabled. To connect to a cluster with token authentication, "
        "run `ray get-auth-token` on the head node and copy the token to ~/.ray/auth_token on "
        "this machine, or to a file that RAY_AUTH_TOKEN_PATH points to."
    )

    def refuse(*args, **kwargs):
        raise AuthenticationError(refused)

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", refuse)
    with pytest.raises(ray_cluster.ClusterError) as info:
        with ray_cluster.ray_session("auto"):
            pass
    message = str(info.value)
    assert message.startswith("cannot connect to the Ray cluster at auto: Token authentication")
    assert "ray get-auth-token" in message and "RAY_AUTH_TOKEN_PATH" in message
    assert "\n" not in message

"""The HL env's compiled subgoal loop (training.envs.hl_rollout) against its Python loop, bit for
bit."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pew_runtime.contract.navigation import SubgoalEnd
from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.grid.actuation import ROBOT_RANGES
from training.envs.hl import HLEnvConfig, HLVecEnv
from training.nets.checkpoint import load_checkpoint
from training.nets.fast_policy import CompiledMLP
from training.worlds.nav_worlds import load_nav_worlds, policy_world_seeds

SPEC = DEFAULT_SPEC
LL = Path(__file__).resolve().parents[1] / "models" / "ll.pt"


@pytest.fixture(scope="module")
def worlds():
    return load_nav_worlds(policy_world_seeds(3), SPEC)


@pytest.fixture(scope="module")
def mlp() -> CompiledMLP:
    actor, _, _ = load_checkpoint(LL)
    return CompiledMLP(actor)


def _pair(worlds, mlp: CompiledMLP, **cfg):
    """The same env twice: the compiled loop (a CompiledMLP LL), and the Python loop (the same
    function behind a plain callable)."""
    config = HLEnvConfig(n_envs=6, world_seeds=(), **cfg)
    fast = HLVecEnv(config, mlp, seed=4, worlds=worlds)
    slow = HLVecEnv(config, lambda obs: mlp(obs), seed=4, worlds=worlds)
    return fast, slow


STATE = ("poses", "scans", "wheels", "time", "path", "goals", "last_action")
ACTUATION = ("velocity", "actual", "previous", "accel", "gain", "delay")


@pytest.mark.parametrize(
    "cfg",
    [
        {"distance_band": (1.0, 3.0)},
        {
            "distance_band": (2.0, 6.0),
            "actuation": ROBOT_RANGES,
            "collision_margin_m": 0.01,
            "episode_time_s": 12.0,
        },
    ],
    ids=["ideal-robot", "randomised-robot-margin-short-episodes"],
)
def test_compiled_subgoal_loop_is_the_python_loop(worlds, mlp: CompiledMLP, cfg: dict) -> None:
    """Random HL actions (grid points and turns) from the same states: every output of every
    step, the env's state, the actuation state and the episode records are the same bits,
    over enough steps that every way a subgoal ends occurs."""
    fast, slow = _pair(worlds, mlp, **cfg)
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(fast.reset(seed=2), slow.reset(seed=2))
    ends: Counter[str] = Counter()
    records = 0
    for _ in range(60):
        actions = rng.integers(0, fast.n_actions, fast.cfg.n_envs)
        got, want = fast.step(actions), slow.step(actions)
        for a, b in zip(got[:4], want[:4], strict=True):
            np.testing.assert_array_equal(a, b)
        info_a, info_b = got[4], want[4]
        assert info_a.keys() == info_b.keys()
        np.testing.assert_array_equal(info_a["step_outcome"], info_b["step_outcome"])
        assert info_a.get("episodes", []) == info_b.get("episodes", [])
        records += len(info_a.get("episodes", []))
        ends.update(str(e) for e in info_a["step_outcome"])
        for name in STATE:
            np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
        for name in ACTUATION:
            a, b = getattr(fast.actuation, name), getattr(slow.actuation, name)
            np.testing.assert_array_equal(a, b, err_msg=name)
        assert fast.trajectories == slow.trajectories
    expected = {SubgoalEnd.REACHED, SubgoalEnd.ROTATED, SubgoalEnd.COLLISION}
    expected |= {SubgoalEnd.EPISODE_TIMEOUT} if "episode_time_s" in cfg else {SubgoalEnd.ARRIVED}
    assert expected <= set(ends), ends
    assert records > 5


def test_compiled_mlp_matches_torch_and_refuses_other_shapes(mlp: CompiledMLP) -> None:
    import torch

    actor, _, _ = load_checkpoint(LL)
    x = np.random.default_rng(0).uniform(-1, 4, (16, SPEC.ll_obs_dim)).astype(np.float32)
    with torch.no_grad():
        want = actor(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(mlp(x), want, atol=1e-5)
    np.testing.assert_array_equal(mlp(x[3:4]), mlp(x)[3:4])  # rows do not see each other
    with pytest.raises(TypeError, match="CompiledMLP runs"):
        nn = torch.nn
        CompiledMLP(nn.Sequential(nn.Linear(3, 3), nn.Tanh(), nn.Linear(3, 2)))


def test_eval_runs_the_compiled_loop_on_request(worlds) -> None:
    """``pew-nav eval --ll-loop compiled`` gives the HL env the CompiledMLP (the training
    loop); the default keeps the numpy LL and the Python loop every documented figure used;
    the compiled loop with the shield, or a loop of another name, is refused."""
    from training.evaluation.evaluate import EvalConfig, make_env
    from training.nets.fast_policy import NumpyMLP

    models = LL.parent
    kw = {"methods": ("hl-lidar",), "worlds": ("val-00",)}
    env, _ = make_env("hl-lidar", EvalConfig(**kw, ll_loop="compiled"), worlds[:1], SPEC, models)
    assert isinstance(env.ll_policy, CompiledMLP)
    env, _ = make_env("hl-lidar", EvalConfig(**kw), worlds[:1], SPEC, models)
    assert type(env.ll_policy) is NumpyMLP
    with pytest.raises(ValueError, match="no shield"):
        EvalConfig(**kw, ll_loop="compiled", shield=True)
    with pytest.raises(ValueError, match="ll_loop must be one of python, compiled"):
        EvalConfig(**kw, ll_loop="numba")

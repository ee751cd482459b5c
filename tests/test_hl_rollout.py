"""The HL env's compiled subgoal loop (training.envs.hl_rollout) against its Python loop: the same
outcomes, and the same numbers to within rounding."""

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
# The two loops are two code paths of float code: numba compiles the pose step with fastmath,
# and how it vectorises (several robots' rows in the Python loop, one in the compiled loop)
# depends on the CPU, so positions may differ in their last bits. Float64 numbers are held to
# TOL (metres, seconds, rad/s), far below what a changed constant or rule makes and far above
# rounding; float32 ones (scans, observations, rewards) to a few of their own rounding steps.
TOL = 1e-9
F32_RTOL = 4 * float(np.finfo(np.float32).eps)


def _close(got, want, what: str) -> None:
    """Floats within TOL (float32 to F32_RTOL besides); everything else, and every shape,
    exactly."""
    if isinstance(got, dict):
        assert got.keys() == want.keys(), what
        for key in got:
            _close(got[key], want[key], f"{what}[{key!r}]")
        return
    if isinstance(got, list) and got and isinstance(got[0], dict | list):
        assert len(got) == len(want), what
        for i, (a, b) in enumerate(zip(got, want, strict=True)):
            _close(a, b, f"{what}[{i}]")
        return
    a, b = np.asarray(got), np.asarray(want)
    assert (a.shape, a.dtype) == (b.shape, b.dtype), what
    if a.dtype.kind == "f":
        rtol = F32_RTOL if a.dtype == np.float32 else 0.0
        np.testing.assert_allclose(a, b, rtol=rtol, atol=TOL, err_msg=what)
    else:
        np.testing.assert_array_equal(a, b, err_msg=what)


def _resync(slow: HLVecEnv, fast: HLVecEnv) -> None:
    """The compiled env's state into the Python env, once compared: each step then starts both
    loops from the same bits, so rounding cannot grow into another trajectory."""
    for name in STATE:
        getattr(slow, name)[...] = getattr(fast, name)
    for name in ACTUATION:
        getattr(slow.actuation, name)[...] = getattr(fast.actuation, name)
    slow.trajectories[:] = [list(t) for t in fast.trajectories]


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
    step, the env's state, the actuation state and the episode records agree (discrete ones
    exactly, numbers within rounding), over enough steps that every way a subgoal ends
    occurs."""
    fast, slow = _pair(worlds, mlp, **cfg)
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(fast.reset(seed=2), slow.reset(seed=2))  # one code path
    ends: Counter[str] = Counter()
    records = 0
    for step in range(60):
        actions = rng.integers(0, fast.n_actions, fast.cfg.n_envs)
        got, want = fast.step(actions), slow.step(actions)
        for name, a, b in zip(
            ("obs", "reward", "terminated", "truncated", "info"), got, want, strict=True
        ):
            _close(a, b, f"step {step} {name}")
        records += len(got[4].get("episodes", []))
        ends.update(str(e) for e in got[4]["step_outcome"])
        for name in STATE:
            _close(getattr(fast, name), getattr(slow, name), f"step {step} {name}")
        for name in ACTUATION:
            a, b = getattr(fast.actuation, name), getattr(slow.actuation, name)
            _close(a, b, f"step {step} actuation.{name}")
        _close(fast.trajectories, slow.trajectories, f"step {step} trajectories")
        _resync(slow, fast)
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

"""pew-nav's tasks as registered Gymnasium envs (training.envs.gym_envs): registered on ``import
training``, each passing gymnasium's checker, worlds by name / seed / map / split, seeding,
the batched backend as a ``gymnasium.vector.VectorEnv``, and a tiny agent that learns through a
registered id."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import BLOCK_YAML, write_map

import training  # noqa: F401  (registers the ids)
from training.envs.gym_envs import PewNavVectorEnv
from training.envs.gym_register import ENV_IDS

pytestmark = pytest.mark.timeout(300)
REPO = Path(__file__).resolve().parent.parent


def test_importing_training_registers_the_four_ids() -> None:
    code = (
        "import gymnasium as gym, training; print(sorted(i for i in gym.registry if 'PewNav' in i))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(sorted(ENV_IDS))
    assert len(ENV_IDS) == 4 and "PewNav/HighLevel-v0" in ENV_IDS


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_each_registered_env_passes_the_gymnasium_checker(env_id: str) -> None:
    env = gym.make(env_id, n_worlds=1)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    for _ in range(5):
        obs, reward, term, trunc, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        if term or trunc:
            obs, _ = env.reset()
    env.close()


def test_seeding_reproduces_episodes() -> None:
    a = gym.make("PewNav/FlatDiscrete-v0", n_worlds=1)
    b = gym.make("PewNav/FlatDiscrete-v0", n_worlds=1)

    def episode(env: gym.Env, seed: int) -> np.ndarray:
        return np.asarray([env.reset(seed=seed)[0]] + [env.step(0)[0] for _ in range(3)])

    np.testing.assert_array_equal(episode(a, 5), episode(b, 5))
    assert not np.array_equal(episode(a, 6), episode(b, 5))


def test_worlds_by_name_seed_map_and_split(tmp_path: Path) -> None:
    named = gym.make("PewNav/LowLevel-v0", world="test-a").unwrapped
    assert [w.world.name for w in named._vec.worlds] == ["test-a"]
    seeded = gym.make("PewNav/LowLevel-v0", world=4321).unwrapped
    assert [w.world.seed for w in seeded._vec.worlds] == [4321]
    test = gym.make("PewNav/FlatContinuous-v0", split="test").unwrapped
    assert sorted(w.world.name for w in test._vec.worlds) == ["test-a", "test-b", "test-c"]
    ros_map = gym.make("PewNav/LowLevel-v0", world=str(write_map(tmp_path, BLOCK_YAML)))
    obs, _ = ros_map.reset(seed=0)
    assert ros_map.observation_space.contains(obs)
    with pytest.raises(ValueError, match="split must be one of"):
        gym.make("PewNav/LowLevel-v0", split="validation")
    labels = gym.make("PewNav/HighLevel-v0", n_worlds=1, perception="labels")
    assert labels.observation_space.shape == (40 + 2 + 45,)
    assert labels.observation_space.contains(labels.reset(seed=0)[0])


def test_the_batched_backend_is_a_gymnasium_vector_env() -> None:
    env = gym.make_vec(
        "PewNav/FlatContinuous-v0",
        num_envs=6,
        vectorization_mode="vector_entry_point",
        n_worlds=2,
        distance_band=(2.0, 3.0),
        episode_time_s=2.0,  # short episodes: some end in the 40 steps below
    )
    assert isinstance(env, PewNavVectorEnv) and isinstance(env, gym.vector.VectorEnv)
    assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = env.reset(seed=0)
    assert obs.shape == (6, 44) and env.observation_space.contains(obs)
    ended = 0
    for _ in range(40):
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        assert reward.shape == (6,) and env.observation_space.contains(obs)
        done = term | trunc
        if done.any():
            np.testing.assert_array_equal(info["_final_obs"], done)
            assert env.single_observation_space.contains(info["final_obs"][done][0])
            ended += int(done.sum())
        else:
            assert "final_obs" not in info
    assert ended >= 6  # every 2 s episode ended at least once in 4 s
    env.close()


def test_a_tiny_agent_learns_through_a_registered_id() -> None:
    """Cross-entropy search over a 6-parameter linear policy (wheels from subgoal bearing and
    distance), one candidate per robot of the registered vector env: the learned policy
    collects far more reward than the initial one (which stands still: 0)."""
    env = gym.make_vec(
        "PewNav/LowLevel-v0", num_envs=16, vectorization_mode="vector_entry_point", n_worlds=2
    )
    beams = 40

    def act(params: np.ndarray, obs: np.ndarray) -> np.ndarray:
        f = np.stack([obs[:, beams + 1], obs[:, beams] / 2.8, np.ones(len(obs))], axis=1)
        return np.tanh(np.einsum("nij,nj->ni", params, f))

    def returns(params: np.ndarray, seed: int, steps: int) -> np.ndarray:
        obs, _ = env.reset(seed=seed)
        total = np.zeros(env.num_envs)
        for _ in range(steps):
            obs, reward, *_ = env.step(act(params, obs))
            total += reward
        return total

    rng = np.random.default_rng(0)
    mean, std = np.zeros((2, 3)), np.ones((2, 3))
    before = returns(np.repeat(mean[None], 16, 0), seed=123, steps=100).mean()
    for it in range(8):
        candidates = mean + std * rng.standard_normal((16, 2, 3))
        fit = returns(candidates, seed=it, steps=60)
        elite = candidates[np.argsort(fit)[-4:]]
        mean, std = elite.mean(axis=0), elite.std(axis=0) + 0.05
    after = returns(np.repeat(mean[None], 16, 0), seed=123, steps=100).mean()
    # 20 per arrival: on average more than one subgoal reached per robot in 10 s.
    assert before == 0.0 and after > 25.0, (before, after)
    env.close()

"""Run plain Gymnasium environments through the same vectorised interface as our envs, so the
algorithms can be checked on standard tasks (Pendulum-v1, CartPole-v1)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class GymVecAdapter:
    """``n`` copies of a Gymnasium env stepped in turn, auto-resetting like ``LLVecEnv``.

    Continuous actions come in [-1, 1] and are scaled to the env's action bounds.
    """

    def __init__(self, env_id: str, n: int = 1, **kwargs: Any) -> None:
        self.envs = [gym.make(env_id, **kwargs) for _ in range(n)]
        space = self.envs[0].action_space
        self.discrete = isinstance(space, gym.spaces.Discrete)
        self.n_actions = int(space.n) if self.discrete else None
        if not self.discrete:
            self.low, self.high = space.low, space.high
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        self._seed = 0

    def reset(self, seed: int | None = None) -> np.ndarray:
        self._seed = 0 if seed is None else seed
        obs = [env.reset(seed=self._seed + k)[0] for k, env in enumerate(self.envs)]
        return np.asarray(obs, dtype=np.float32)

    def step(self, actions: np.ndarray):
        obs, rew, term, trunc, done_idx, final = [], [], [], [], [], []
        for k, (env, a) in enumerate(zip(self.envs, actions, strict=True)):
            if self.discrete:
                a = int(a)
            else:
                a = self.low + (np.clip(a, -1, 1) + 1) * 0.5 * (self.high - self.low)
            o, r, te, tr, _ = env.step(a)
            if te or tr:
                done_idx.append(k)
                final.append(o)
                o, _ = env.reset()
            obs.append(o)
            rew.append(r)
            term.append(te)
            trunc.append(tr)
        info: dict[str, Any] = {"arrived": np.asarray(term)}
        if done_idx:
            info["done_idx"] = np.asarray(done_idx)
            info["final_obs"] = np.asarray(final, dtype=np.float32)
        return (
            np.asarray(obs, dtype=np.float32),
            np.asarray(rew, dtype=np.float32),
            np.asarray(term),
            np.asarray(trunc),
            info,
        )

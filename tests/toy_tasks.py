"""Toy RL tasks with known solutions, for checking the algorithms (and their Ray rollouts)."""

from __future__ import annotations

import numpy as np


class ReachTarget:
    """Contextual bandit: observe a target in [-1, 1]^2, reward -|a - target|^2, one-step episodes.
    The optimal actor is the identity, so how close the actor gets measures learning."""

    obs_dim = 2

    def __init__(self, n: int = 8, seed: int = 0):
        self.n, self.rng = n, np.random.default_rng(seed)

    def reset(self, seed=None):
        self.target = self.rng.uniform(-0.9, 0.9, (self.n, 2)).astype(np.float32)
        return self.target.copy()

    def step(self, actions):
        reward = -((actions - self.target) ** 2).sum(1).astype(np.float32)
        final = self.target.copy()
        done = np.ones(self.n, dtype=bool)
        obs = self.reset()
        info = {"done_idx": np.arange(self.n), "final_obs": final, "arrived": done}
        return obs, reward, done, np.zeros(self.n, dtype=bool), info


class Chain:
    """Walk a 1-D chain of 8 cells to the right end (+1) before 20 steps; 3 actions, one good."""

    obs_dim = 8

    def __init__(self, n: int = 8):
        self.n = n
        self.pos = np.zeros(n, dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)

    def _obs(self):
        return np.eye(8, dtype=np.float32)[self.pos]

    def reset(self, seed=None):
        self.pos[:] = 0
        self.t[:] = 0
        return self._obs()

    def step(self, actions):
        self.pos = np.clip(self.pos + np.asarray(actions) - 1, 0, 7)
        self.t += 1
        term = self.pos == 7
        trunc = (self.t >= 20) & ~term
        reward = np.where(term, 1.0, -0.01).astype(np.float32)
        obs = self._obs()
        info = {}
        done = np.flatnonzero(term | trunc)
        if len(done):
            info = {
                "done_idx": done,
                "final_obs": obs[done].copy(),
                "outcome": np.where(term, "arrived", "timeout"),
            }
            self.pos[done] = 0
            self.t[done] = 0
            obs = self._obs()
        return obs, reward, term, trunc, info

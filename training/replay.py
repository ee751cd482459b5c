"""A flat numpy replay buffer: preallocated, circular, uniform sampling."""

from __future__ import annotations

from typing import Any

import numpy as np


class ReplayBuffer:
    def __init__(
        self, capacity: int, obs_dim: int, act_shape: tuple[int, ...], act_dtype=np.float32
    ):
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((self.capacity, *act_shape), dtype=act_dtype)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        # ``discount`` stores gamma^k * (1 - terminated) so variable-length (SMDP) steps fit too.
        self.discount = np.zeros(self.capacity, dtype=np.float32)
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        discount: np.ndarray,
    ) -> None:
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.discount[idx] = next_obs, discount
        self.full = self.full or self.pos + n >= self.capacity
        self.pos = int((self.pos + n) % self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        idx = rng.integers(0, len(self), batch_size)
        return {
            "obs": self.obs[idx],
            "actions": self.actions[idx],
            "rewards": self.rewards[idx],
            "next_obs": self.next_obs[idx],
            "discount": self.discount[idx],
        }

    def state(self) -> dict[str, Any]:
        n = len(self)
        return {
            "obs": self.obs[:n].copy(),
            "next_obs": self.next_obs[:n].copy(),
            "actions": self.actions[:n].copy(),
            "rewards": self.rewards[:n].copy(),
            "discount": self.discount[:n].copy(),
            "pos": self.pos,
            "full": self.full,
        }

    def load(self, state: dict[str, Any]) -> None:
        n = len(state["rewards"])
        for key in ("obs", "next_obs", "actions", "rewards", "discount"):
            getattr(self, key)[:n] = state[key]
        self.pos, self.full = int(state["pos"]), bool(state["full"])

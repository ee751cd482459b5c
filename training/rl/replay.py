"""A flat numpy replay buffer: preallocated, circular, uniform sampling."""

from __future__ import annotations

from typing import Any

import numpy as np


class ReplayBuffer:
    FIELDS = ("obs", "actions", "rewards", "next_obs", "discount")  # what ``add`` takes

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


def next_obs_for_replay(next_obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """Vectorised envs auto-reset finished slots, so their ``next_obs`` is already the next
    episode's start: the replay buffer needs the terminal observation instead."""
    stored = next_obs.copy()
    if "done_idx" in info:
        stored[info["done_idx"]] = info["final_obs"]
    return stored


def log_finished_episodes(
    log: Any,
    step: int,
    ep_return: np.ndarray,
    reward: np.ndarray,
    term: np.ndarray,
    trunc: np.ndarray,
    info: dict[str, Any],
) -> None:
    """Accumulate returns and log each finished episode's return and outcome (the env's own
    ``outcome`` when it reports one, else arrival/collision flags, else terminal = arrived)."""
    ep_return += reward
    for k in np.flatnonzero(term | trunc):
        if "outcome" in info:
            outcome = str(info["outcome"][k])
        elif "collided" in info and info["collided"][k]:
            outcome = "collision"
        elif "arrived" in info:
            outcome = "arrived" if info["arrived"][k] else "timeout"
        else:
            outcome = "arrived" if term[k] else "timeout"
        log.add(step, float(ep_return[k]), outcome)
        ep_return[k] = 0.0

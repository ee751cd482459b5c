"""DDPG (Lillicrap et al. 2015) for the low-level policy and the flat baseline, cleanrl-style.

Reads top to bottom: config, the two update functions, the learner, its exploring policy.
The loop is :mod:`training.rl.off_policy`'s, shared with DQN. ``train(cfg, env) -> Path`` is
importable (tests call it with tiny budgets); the env is a vectorised env as that module says
(``LLVecEnv`` and ``GymVecAdapter`` are), with actions in [-1, 1].

Speed on this CPU (measured, see the issue notes): fused Adam, one torch thread, and several
updates per vectorised env step; bf16 autocast is available but off (it broke Pendulum-v1).

Stability: plain DDPG (the paper's algorithm, ``twin_critics=False, target_noise=0``) learned
the LL task to ~0.7 success and then collapsed to 0.27 (measured, runs/ll at 50k -> 89k steps),
the critic's overestimation feeding on itself. ``twin_critics`` and ``target_noise`` add TD3's
two fixes (Fujimoto et al. 2018): the target takes the smaller of two critics' estimates, and
the target action is smoothed with clipped noise. The actor and the exported network are
unchanged, so the runtime cannot tell which variant trained it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pew_runtime.contract.spec import Spec
from training.nets.policy import Actor, Critic
from training.rl.off_policy import LocalCollector, OffPolicyLearner, VecEnv, train_off_policy
from training.rl.replay import ReplayBuffer


@dataclass
class DDPGConfig:
    out: str = "runs/ll"
    role: str = "ll"
    total_steps: int = 300_000  # environment steps summed over the parallel envs
    hidden: int = 512
    buffer_size: int = 300_000
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    exploration_noise: float = 0.2  # gaussian std on the [-1, 1] action
    learning_starts: int = 5_000
    updates_per_env_step: float = 0.25  # gradient updates per environment step (UTD ratio)
    policy_delay: int = 2
    twin_critics: bool = False  # TD3's clipped double-Q target
    target_noise: float = 0.0  # TD3's target policy smoothing: std on the target action
    target_noise_clip: float = 0.5
    bf16: bool = (
        False  # bf16 autocast is 3.3x faster per update here but DDPG then failed Pendulum-v1
    )
    seed: int = 0
    save_every: int = 50_000
    threads: int = 1  # 2 torch threads on shared cores ran 15-40x slower (measured)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def critic_update(
    batch: dict[str, torch.Tensor],
    actor_t: nn.Module,
    critics: list[nn.Module],
    critics_t: list[nn.Module],
    opt: torch.optim.Optimizer,
    cfg: DDPGConfig,
) -> float:
    """One step on every critic towards the shared target (the min over the target critics)."""
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=cfg.bf16):
        next_a = actor_t(batch["next_obs"]).float()
        if cfg.target_noise > 0:
            noise = torch.randn_like(next_a) * cfg.target_noise
            next_a = (next_a + noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)).clamp(
                -1, 1
            )
        next_q = torch.stack([c(batch["next_obs"], next_a).float() for c in critics_t]).amin(0)
    target = batch["rewards"] + batch["discount"] * next_q
    with torch.autocast("cpu", torch.bfloat16, enabled=cfg.bf16):
        loss = sum(
            nn.functional.mse_loss(c(batch["obs"], batch["actions"]).float(), target)
            for c in critics
        )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


def actor_update(
    batch: dict[str, torch.Tensor],
    actor: nn.Module,
    critic: nn.Module,
    opt: torch.optim.Optimizer,
    bf16: bool,
) -> float:
    with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        loss = -critic(batch["obs"], actor(batch["obs"])).float().mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


class DDPGLearner(OffPolicyLearner):
    """DDPG's networks, optimisers and update; the rest of a run is ``OffPolicyLearner``'s."""

    algo, title = "ddpg", "DDPG"

    def __init__(self, cfg: DDPGConfig, spec: Spec, obs_scale: torch.Tensor, obs_dim: int) -> None:
        super().__init__(cfg, spec, obs_scale)
        self.actor = Actor(obs_scale, cfg.hidden)
        n_critics = 2 if cfg.twin_critics else 1
        self.critics = [Critic(obs_scale, cfg.hidden) for _ in range(n_critics)]
        self.actor_t, self.critics_t = copy.deepcopy(self.actor), copy.deepcopy(self.critics)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=True)
        critic_params = [p for c in self.critics for p in c.parameters()]
        self.opt_c = torch.optim.Adam(critic_params, lr=cfg.critic_lr, fused=True)
        self.buffer = ReplayBuffer(cfg.buffer_size, obs_dim, (2,))
        self.resume()

    @property
    def policy(self) -> nn.Module:
        return self.actor

    def fresh_policy(self) -> nn.Module:
        return Actor(self.obs_scale, self.cfg.hidden)

    def explorer(self, net: nn.Module) -> DDPGExplorer:
        return DDPGExplorer(self.cfg, net)

    def load_train_state(self, state: dict[str, Any]) -> None:
        cfg, ckpt = self.cfg, self.ckpt
        self.actor.load_state_dict(state["model"])
        ts = state["train_state"]
        if "critic" in ts:  # written before twin critics existed
            ts["critics"], ts["critics_t"] = [ts["critic"]], [ts["critic_t"]]
        if len(ts["critics"]) != len(self.critics):
            raise ValueError(
                f"{ckpt} was trained with {len(ts['critics'])} critic(s), the config asks for "
                f"{len(self.critics)} (twin_critics={cfg.twin_critics}); use another --out"
            )
        for c, c_t, sc, sc_t in zip(
            self.critics, self.critics_t, ts["critics"], ts["critics_t"], strict=True
        ):
            c.load_state_dict(sc)
            c_t.load_state_dict(sc_t)
        targets = ((self.actor_t, "actor_t"), (self.opt_a, "opt_a"), (self.opt_c, "opt_c"))
        for module, key in targets:
            module.load_state_dict(ts[key])

    def net_kwargs(self) -> dict[str, Any]:
        return {"hidden": self.cfg.hidden, "obs_dim": len(self.obs_scale)}

    def train_state(self) -> dict[str, Any]:
        return {
            "critics": [c.state_dict() for c in self.critics],
            "actor_t": self.actor_t.state_dict(),
            "critics_t": [c.state_dict() for c in self.critics_t],
            "opt_a": self.opt_a.state_dict(),
            "opt_c": self.opt_c.state_dict(),
        }

    def update(self, batch: dict[str, np.ndarray]) -> None:
        cfg = self.cfg
        b = {k: torch.from_numpy(v) for k, v in batch.items()}
        critic_update(b, self.actor_t, self.critics, self.critics_t, self.opt_c, cfg)
        if self.updates % cfg.policy_delay == 0:
            actor_update(b, self.actor, self.critics[0], self.opt_a, cfg.bf16)
            soft_update(self.actor_t, self.actor, cfg.tau)
            for c_t, c in zip(self.critics_t, self.critics, strict=True):
                soft_update(c_t, c, cfg.tau)


def explore_actions(
    cfg: DDPGConfig, actor: nn.Module, obs: np.ndarray, step: int, rng: np.random.Generator
) -> np.ndarray:
    """Uniform actions before ``learning_starts``, then the actor's plus gaussian noise."""
    if step < cfg.learning_starts:
        return rng.uniform(-1, 1, (len(obs), 2))
    with torch.no_grad():
        actions = actor(torch.from_numpy(obs)).numpy()
    return np.clip(actions + rng.normal(0, cfg.exploration_noise, actions.shape), -1, 1)


@dataclass
class DDPGExplorer:
    """DDPG's exploring policy (:func:`explore_actions`) over ``net``."""

    cfg: DDPGConfig
    net: nn.Module

    def __call__(
        self, obs: np.ndarray, step: int, rng: np.random.Generator, env: Any
    ) -> np.ndarray:
        return explore_actions(self.cfg, self.net, obs, step, rng)


def train(
    cfg: DDPGConfig, env: VecEnv, spec: Spec, obs_scale: torch.Tensor, progress: bool = True
) -> Path:
    """Train in ``env`` (resuming from ``cfg.out/checkpoint.pt`` when present); returns the
    checkpoint. The caller keeps ``env`` (and closes it)."""
    with LocalCollector(env) as collector:
        return train_off_policy(
            lambda info: DDPGLearner(cfg, spec, obs_scale, info["obs_dim"]), collector, progress
        )

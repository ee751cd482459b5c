"""DQN (Mnih et al. 2015) for the high-level policy, and Double DQN (van Hasselt et al. 2016)
for the discrete baseline, cleanrl-style.

The loop is :mod:`training.rl.off_policy`'s, shared with DDPG. ``train(cfg, env, spec,
obs_scale, n_actions) -> Path``; the env is vectorised as that module says, with discrete
actions. For the HL env one step is one subgoal decision.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pew_runtime.contract.navigation import greedy_allowed, turn_back_mask
from pew_runtime.contract.spec import Spec
from training.nets.checkpoint import read_checkpoint
from training.nets.policy import QNet
from training.rl.off_policy import LocalCollector, OffPolicyLearner, train_off_policy
from training.rl.replay import ReplayBuffer


@dataclass
class DQNConfig:
    out: str = "runs/hl"
    role: str = "hl"
    total_steps: int = 100_000  # decisions summed over the parallel envs
    hidden: tuple[int, int] = (512, 256)
    double: bool = False  # Double DQN targets (the discrete baseline uses them)
    buffer_size: int = 100_000
    batch_size: int = 128
    gamma: float = 0.99
    lr: float = 3e-4
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_fraction: float = 0.4
    learning_starts: int = 2_000
    updates_per_env_step: float = 0.5
    target_tau: float = 0.01
    grad_clip: float = 10.0
    bf16: bool = False  # small nets: autocast overhead outweighs the gain (measured)
    seed: int = 0
    save_every: int = 20_000
    threads: int = 1  # 2 torch threads on shared cores ran 15-40x slower (measured)
    net_extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    # HL only: no rotation right after one the other way, in acting and in the TD target
    # (pew_runtime.contract.navigation.turn_back_mask); the env must expose ``last_action``.
    no_turn_back: bool = False
    # Fine-tuning: a checkpoint (a run's or a published one) whose Q-network starts this run
    # in place of random weights; read once, when the run has no checkpoint of its own yet.
    init_from: str = ""
    # HL only: the env's LL commands pass DWA's admissibility check (navigation.shield), so the
    # HL learns over the LL the robot runs by default; recorded, applied by the env factory.
    shield: bool = False


def epsilon(cfg: DQNConfig, step: int) -> float:
    frac = min(1.0, step / max(1.0, cfg.eps_decay_fraction * cfg.total_steps))
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def td_update(
    batch: dict[str, torch.Tensor],
    q: nn.Module,
    q_t: nn.Module,
    opt: torch.optim.Optimizer,
    cfg: DQNConfig,
) -> float:
    with torch.no_grad():
        next_q_t = q_t(batch["next_obs"])
        allowed = batch.get("next_allowed")
        if allowed is not None:  # the next state's actions are limited by this one
            next_q_t = next_q_t.masked_fill(~allowed, -torch.inf)
        if cfg.double:  # the online net picks, the target net evaluates
            q_next = q(batch["next_obs"])
            if allowed is not None:
                q_next = q_next.masked_fill(~allowed, -torch.inf)
            best = q_next.argmax(dim=1, keepdim=True)
            next_v = next_q_t.gather(1, best).squeeze(1)
        else:
            next_v = next_q_t.max(dim=1).values
        target = batch["rewards"] + batch["discount"] * next_v
    with torch.autocast("cpu", torch.bfloat16, enabled=cfg.bf16):
        pred = q(batch["obs"]).float().gather(1, batch["actions"].long().unsqueeze(1)).squeeze(1)
    loss = nn.functional.smooth_l1_loss(pred, target)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(q.parameters(), cfg.grad_clip)
    opt.step()
    return loss.item()


class DQNLearner(OffPolicyLearner):
    """DQN's networks, optimiser and update; the rest of a run is ``OffPolicyLearner``'s."""

    algo, title = "dqn", "DQN"

    def __init__(self, cfg: DQNConfig, spec: Spec, obs_scale: torch.Tensor, n_actions: int) -> None:
        super().__init__(cfg, spec, obs_scale)
        self.n_actions = n_actions
        self.q = QNet(obs_scale, n_actions, tuple(cfg.hidden))  # type: ignore[arg-type]
        self.q_t = copy.deepcopy(self.q)
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.buffer = ReplayBuffer(cfg.buffer_size, len(obs_scale), (), act_dtype=np.int64)
        self.resume()

    @property
    def policy(self) -> nn.Module:
        return self.q

    def fresh_policy(self) -> nn.Module:
        return QNet(self.obs_scale, self.n_actions, tuple(self.cfg.hidden))  # type: ignore[arg-type]

    def explorer(self, net: nn.Module) -> DQNExplorer:
        return DQNExplorer(self.cfg, self.spec, self.n_actions, net)

    @property
    def x_label(self) -> str:
        return "HL decisions" if self.cfg.role != "ddqn-discrete" else "environment steps"

    def load_train_state(self, state: dict[str, Any]) -> None:
        self.q.load_state_dict(state["model"])
        ts = state["train_state"]
        self.q_t.load_state_dict(ts["q_t"])
        self.opt.load_state_dict(ts["opt"])

    def start_fresh(self) -> None:
        if self.cfg.init_from:
            self._init_weights(Path(self.cfg.init_from))

    def _init_weights(self, path: Path) -> None:
        """Start from ``path``'s Q-network (online and target nets alike), refusing one of
        another role, shape or turn-back rule: fine-tuning must not change what is learned."""
        state = read_checkpoint(path)
        cfg = self.cfg
        if state.get("role") != cfg.role:
            raise ValueError(f"{path} is a {state.get('role')!r} checkpoint, not {cfg.role!r}")
        net = state.get("net", {})
        want = {"hidden": list(cfg.hidden), "n_actions": self.n_actions}
        want |= {"obs_dim": len(self.obs_scale), **cfg.net_extra}
        got = {k: list(v) if k == "hidden" else v for k, v in net.items() if k in want}
        if got != want:
            raise ValueError(f"{path} holds a Q-network of {got}, this run needs {want}")
        rule = bool(state.get("config", {}).get("no_turn_back", False))
        if rule != cfg.no_turn_back:
            flag = "with" if rule else "without"
            raise ValueError(
                f"{path} was trained {flag} the turn-back rule: fine-tune it {flag} --no-turn-back"
            )
        self.q.load_state_dict(state["model"])
        self.q_t.load_state_dict(state["model"])

    def net_kwargs(self) -> dict[str, Any]:
        return {
            "hidden": list(self.cfg.hidden),
            "n_actions": self.n_actions,
            "obs_dim": len(self.obs_scale),
            **self.cfg.net_extra,
        }

    def train_state(self) -> dict[str, Any]:
        return {"q_t": self.q_t.state_dict(), "opt": self.opt.state_dict()}

    def update(self, batch: dict[str, np.ndarray]) -> None:
        cfg = self.cfg
        b = {k: torch.from_numpy(v) for k, v in batch.items()}
        if cfg.no_turn_back:
            b["next_allowed"] = torch.from_numpy(turn_back_mask(batch["actions"], self.spec))
        td_update(b, self.q, self.q_t, self.opt, cfg)
        with torch.no_grad():
            torch._foreach_lerp_(
                list(self.q_t.parameters()), list(self.q.parameters()), cfg.target_tau
            )


@dataclass
class DQNExplorer:
    """Epsilon-greedy over ``net``'s Q-values; with ``no_turn_back`` both the greedy and the
    random action keep to ``turn_back_mask`` of the env's ``last_action``."""

    cfg: DQNConfig
    spec: Spec
    n_actions: int
    net: nn.Module

    def __call__(
        self, obs: np.ndarray, step: int, rng: np.random.Generator, env: Any
    ) -> np.ndarray:
        cfg, n_envs = self.cfg, len(obs)
        with torch.no_grad():
            q_values = self.net(torch.from_numpy(obs)).numpy()
        explore = rng.random(n_envs) < epsilon(cfg, step)
        if cfg.no_turn_back:
            allowed = turn_back_mask(env.last_action, self.spec)
            greedy = greedy_allowed(q_values, env.last_action, self.spec)
            # uniform over the allowed actions: the largest of random keys where allowed
            randoms = np.where(allowed, rng.random(allowed.shape), -1.0).argmax(axis=1)
        else:
            greedy = q_values.argmax(axis=1)
            randoms = rng.integers(0, self.n_actions, n_envs)
        return np.where(explore, randoms, greedy)


def train(
    cfg: DQNConfig,
    env: Any,
    spec: Spec,
    obs_scale: torch.Tensor,
    n_actions: int,
    progress: bool = True,
) -> Path:
    """Train in ``env`` (resuming from ``cfg.out/checkpoint.pt`` when present); returns the
    checkpoint. The caller keeps ``env`` (and closes it)."""
    with LocalCollector(env) as collector:
        return train_off_policy(
            lambda info: DQNLearner(cfg, spec, obs_scale, n_actions), collector, progress
        )

"""DQN (Mnih et al. 2015) for the high-level policy, and Double DQN (van Hasselt et al. 2016)
for the discrete baseline, cleanrl-style.

``train(cfg, env, spec, obs_scale) -> Path``; the env is vectorised with discrete actions and
the same contract as in :mod:`training.rl.ddpg` (auto-reset, ``final_obs``/``done_idx`` in info).
For the HL env one step is one subgoal decision (an SMDP step); the env reports the discount
to use in ``info["discount_steps"]`` when a decision spans several ticks (else 1).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from pew_runtime.contract.navigation import greedy_allowed, turn_back_mask
from pew_runtime.contract.spec import Spec
from training.curves import EpisodeLog, plot_learning_curve
from training.nets.checkpoint import (
    read_checkpoint,
    reward_of,
    same_reward,
    save_checkpoint,
    trained_on,
)
from training.nets.policy import QNet
from training.rl.replay import ReplayBuffer, log_finished_episodes, next_obs_for_replay
from training.threads import set_threads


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


class DQNLearner:
    """Everything of a DQN run but the env: networks, optimiser, replay, log, counters, the rng,
    resuming and saving. ``train`` below drives it from one vectorised env in this process;
    ``training.cluster.collect`` feeds it transitions from Ray rollout actors instead."""

    def __init__(self, cfg: DQNConfig, spec: Spec, obs_scale: torch.Tensor, n_actions: int) -> None:
        set_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.cfg, self.spec, self.obs_scale, self.n_actions = cfg, spec, obs_scale, n_actions
        self.rng = np.random.default_rng(cfg.seed)
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt = self.out / "checkpoint.pt"
        self.q = QNet(obs_scale, n_actions, tuple(cfg.hidden))  # type: ignore[arg-type]
        self.q_t = copy.deepcopy(self.q)
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.buffer = ReplayBuffer(cfg.buffer_size, len(obs_scale), (), act_dtype=np.int64)
        self.log = EpisodeLog()
        self.step, self.updates, self.wall = 0, 0, 0.0
        # The checkpoint's ``worlds`` entry: set from the env by whoever drives the learner.
        self.worlds: dict[str, list[str]] = {"trained": [], "selected": []}
        self.reward: dict[str, float] = {}  # the ``reward`` entry, likewise
        if self.ckpt.exists():
            state = read_checkpoint(self.ckpt)
            self.q.load_state_dict(state["model"])
            ts = state["train_state"]
            self.q_t.load_state_dict(ts["q_t"])
            self.opt.load_state_dict(ts["opt"])
            self.buffer.load(ts["buffer"])
            self.log = EpisodeLog.from_state(ts["log"])
            self.reward = dict(state.get("reward", {}))
            self.step, self.updates, self.wall = state["step"], ts["updates"], state["wall_s"]
            self.rng = np.random.default_rng([cfg.seed, self.step])
        elif cfg.init_from:
            self._init_weights(Path(cfg.init_from))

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

    def save(self) -> None:
        cfg = self.cfg
        net = {
            "hidden": list(cfg.hidden),
            "n_actions": self.n_actions,
            "obs_dim": len(self.obs_scale),
            **cfg.net_extra,
        }
        save_checkpoint(
            self.ckpt,
            role=cfg.role,
            model=self.q,
            net=net,
            spec=self.spec,
            config=dataclasses.asdict(cfg),
            step=self.step,
            wall_s=self.wall,
            worlds=self.worlds,
            reward=self.reward,
            train_state={
                "q_t": self.q_t.state_dict(),
                "opt": self.opt.state_dict(),
                "buffer": self.buffer.state(),
                "updates": self.updates,
                "log": self.log.state(),
            },
        )
        x_label = "HL decisions" if cfg.role != "ddqn-discrete" else "environment steps"
        plot_learning_curve(
            self.log, self.out / "learning_curve.png", f"DQN {cfg.role}", x_label=x_label
        )

    def learn(self) -> None:
        """The updates owed for the decisions so far (``updates_per_env_step`` per decision)."""
        cfg = self.cfg
        if self.step < cfg.learning_starts:
            return
        n_updates = int(self.step * cfg.updates_per_env_step) - self.updates
        for _ in range(max(n_updates, 0)):
            batch = self.buffer.sample(self.rng, cfg.batch_size)
            b = {k: torch.from_numpy(v) for k, v in batch.items()}
            if cfg.no_turn_back:
                b["next_allowed"] = torch.from_numpy(turn_back_mask(batch["actions"], self.spec))
            td_update(b, self.q, self.q_t, self.opt, cfg)
            with torch.no_grad():
                torch._foreach_lerp_(
                    list(self.q_t.parameters()), list(self.q.parameters()), cfg.target_tau
                )
            self.updates += 1


def train(
    cfg: DQNConfig,
    env: Any,
    spec: Spec,
    obs_scale: torch.Tensor,
    n_actions: int,
    progress: bool = True,
) -> Path:
    learner = DQNLearner(cfg, spec, obs_scale, n_actions)
    q, rng, log = learner.q, learner.rng, learner.log
    learner.worlds = trained_on(env, learner.worlds)
    learner.reward = same_reward(learner.ckpt, learner.reward, reward_of(env))
    obs = env.reset(seed=int(rng.integers(2**31)))
    n_envs = len(obs)
    ep_return = np.zeros(n_envs)
    bar = tqdm(
        total=cfg.total_steps,
        initial=learner.step,
        desc=f"dqn {cfg.role}",
        unit="step",
        disable=not progress,
        mininterval=2.0,
    )
    next_save = (learner.step // cfg.save_every + 1) * cfg.save_every
    while learner.step < cfg.total_steps:
        t0 = time.perf_counter()
        with torch.no_grad():
            q_values = q(torch.from_numpy(obs)).numpy()
        explore = rng.random(n_envs) < epsilon(cfg, learner.step)
        if cfg.no_turn_back:
            allowed = turn_back_mask(env.last_action, spec)
            greedy = greedy_allowed(q_values, env.last_action, spec)
            # uniform over the allowed actions: the largest of random keys where allowed
            randoms = np.where(allowed, rng.random(allowed.shape), -1.0).argmax(axis=1)
        else:
            greedy = q_values.argmax(axis=1)
            randoms = rng.integers(0, n_actions, n_envs)
        actions = np.where(explore, randoms, greedy)
        next_obs, reward, term, trunc, info = env.step(actions)
        stored_next = next_obs_for_replay(next_obs, info)
        k_steps = info.get("discount_steps", np.ones(n_envs))
        discount = (cfg.gamma**k_steps) * (1.0 - term.astype(np.float32))
        learner.buffer.add(obs, actions, reward, stored_next, discount.astype(np.float32))
        log_finished_episodes(log, learner.step, ep_return, reward, term, trunc, info)
        obs = next_obs
        learner.step += n_envs
        learner.learn()
        learner.wall += time.perf_counter() - t0
        bar.update(n_envs)
        if log.returns:
            bar.set_postfix(ret=f"{log.recent_mean():.2f}", success=f"{log.recent_success():.2f}")
        if learner.step >= next_save:
            learner.worlds = trained_on(env, learner.worlds)  # a streamed env's homes grow
            learner.save()
            next_save += cfg.save_every
    bar.close()
    learner.worlds = trained_on(env, learner.worlds)  # a streamed env's homes grow
    learner.save()
    return learner.ckpt

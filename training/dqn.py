"""DQN (Mnih et al. 2015) for the high-level policy, and Double DQN (van Hasselt et al. 2016)
for the discrete baseline, cleanrl-style.

``train(cfg, env, spec, obs_scale) -> Path``; the env is vectorised with discrete actions and
the same contract as in :mod:`training.ddpg` (auto-reset, ``final_obs``/``done_idx`` in info).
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

from pew_runtime.spec import Spec
from training.checkpoint import read_checkpoint, save_checkpoint, trained_on
from training.curves import EpisodeLog, plot_learning_curve
from training.policy_nets import QNet
from training.replay import ReplayBuffer, log_finished_episodes, next_obs_for_replay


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
        if cfg.double:  # the online net picks, the target net evaluates
            best = q(batch["next_obs"]).argmax(dim=1, keepdim=True)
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


def train(
    cfg: DQNConfig,
    env: Any,
    spec: Spec,
    obs_scale: torch.Tensor,
    n_actions: int,
    progress: bool = True,
) -> Path:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint.pt"

    q = QNet(obs_scale, n_actions, tuple(cfg.hidden))  # type: ignore[arg-type]
    q_t = copy.deepcopy(q)
    opt = torch.optim.Adam(q.parameters(), lr=cfg.lr)
    buffer = ReplayBuffer(cfg.buffer_size, len(obs_scale), (), act_dtype=np.int64)
    log = EpisodeLog()
    step, updates, wall = 0, 0, 0.0
    if ckpt.exists():
        state = read_checkpoint(ckpt)
        q.load_state_dict(state["model"])
        ts = state["train_state"]
        q_t.load_state_dict(ts["q_t"])
        opt.load_state_dict(ts["opt"])
        buffer.load(ts["buffer"])
        log = EpisodeLog.from_state(ts["log"])
        step, updates, wall = state["step"], ts["updates"], state["wall_s"]
        rng = np.random.default_rng([cfg.seed, step])

    def save() -> None:
        net = {
            "hidden": list(cfg.hidden),
            "n_actions": n_actions,
            "obs_dim": len(obs_scale),
            **cfg.net_extra,
        }
        save_checkpoint(
            ckpt,
            role=cfg.role,
            model=q,
            net=net,
            spec=spec,
            config=dataclasses.asdict(cfg),
            step=step,
            wall_s=wall,
            worlds=trained_on(env),
            train_state={
                "q_t": q_t.state_dict(),
                "opt": opt.state_dict(),
                "buffer": buffer.state(),
                "updates": updates,
                "log": log.state(),
            },
        )
        plot_learning_curve(log, out / "learning_curve.png", f"DQN {cfg.role}")

    obs = env.reset(seed=int(rng.integers(2**31)))
    n_envs = len(obs)
    ep_return = np.zeros(n_envs)
    bar = tqdm(
        total=cfg.total_steps,
        initial=step,
        desc=f"dqn {cfg.role}",
        unit="step",
        disable=not progress,
        mininterval=2.0,
    )
    next_save = (step // cfg.save_every + 1) * cfg.save_every
    while step < cfg.total_steps:
        t0 = time.perf_counter()
        with torch.no_grad():
            greedy = q(torch.from_numpy(obs)).argmax(dim=1).numpy()
        explore = rng.random(n_envs) < epsilon(cfg, step)
        actions = np.where(explore, rng.integers(0, n_actions, n_envs), greedy)
        next_obs, reward, term, trunc, info = env.step(actions)
        stored_next = next_obs_for_replay(next_obs, info)
        k_steps = info.get("discount_steps", np.ones(n_envs))
        discount = (cfg.gamma**k_steps) * (1.0 - term.astype(np.float32))
        buffer.add(obs, actions, reward, stored_next, discount.astype(np.float32))
        log_finished_episodes(log, step, ep_return, reward, term, trunc, info)
        obs = next_obs
        step += n_envs

        if step >= cfg.learning_starts:
            n_updates = int(step * cfg.updates_per_env_step) - updates
            for _ in range(max(n_updates, 0)):
                b = {k: torch.from_numpy(v) for k, v in buffer.sample(rng, cfg.batch_size).items()}
                td_update(b, q, q_t, opt, cfg)
                with torch.no_grad():
                    torch._foreach_lerp_(
                        list(q_t.parameters()), list(q.parameters()), cfg.target_tau
                    )
                updates += 1
        wall += time.perf_counter() - t0
        bar.update(n_envs)
        if log.returns:
            bar.set_postfix(ret=f"{log.recent_mean():.2f}", success=f"{log.recent_success():.2f}")
        if step >= next_save:
            save()
            next_save += cfg.save_every
    bar.close()
    save()
    return ckpt

"""``pew-nav train METHOD``: the paper's method, its baselines and its ablations, by name.

* ``pew-hrl``      HL DQN with PEW + the LL DDPG (the paper's method);
* ``hl-lidar``     ablation: HL without PEW (Lidar + Target);
* ``hl-lidar-rgb`` ablation: HL with ResNet18 RGB features (the PEW model's encoder, frozen);
* ``ddpg-flat``    baseline, Tai et al. 2017: flat DDPG to the final target;
* ``ddqn-discrete`` baseline, Marchesini & Farinelli 2020: Double DQN over 5 discrete actions.

The HL methods need a trained LL checkpoint (``pew-nav train ll``) and, for ``pew-hrl`` and
``hl-lidar-rgb``, a trained PEW checkpoint (``pew-nav train pew``).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pew_runtime.spec import DEFAULT_SPEC, Spec
from training.checkpoint import load_checkpoint
from training.ddpg import DDPGConfig
from training.ddpg import train as train_ddpg
from training.dqn import DQNConfig
from training.dqn import train as train_dqn
from training.flat_env import FlatEnvConfig, FlatNavVecEnv
from training.hl_env import HLEnvConfig, HLVecEnv
from training.nav_worlds import load_nav_worlds, policy_world_seeds
from training.perception import NoPerception, PewLabelPerception, model_perception
from training.policy_nets import hl_obs_scale, ll_obs_scale

HL_METHODS = {
    "pew-hrl": ("hl", "pew"),
    "hl-lidar": ("hl-lidar", "lidar"),
    "hl-lidar-rgb": ("hl-lidar-rgb", "lidar-rgb"),
}
FLAT_METHODS = {"ddpg-flat": "continuous", "ddqn-discrete": "discrete"}
METHODS = (*HL_METHODS, *FLAT_METHODS)

# Budgets: decisions for the HL (the paper: 60,000 episodes), env steps for the flat baselines.
HL_PRESETS: dict[str, dict[str, Any]] = {
    "ci": dict(
        dqn=dict(
            total_steps=64,
            hidden=(32, 16),
            learning_starts=16,
            batch_size=16,
            buffer_size=500,
            save_every=10**9,
        ),
        env=dict(n_envs=4),
        worlds=1,
    ),
    "default": dict(dqn=dict(total_steps=40_000), env=dict(n_envs=16), worlds=10),
    "paper": dict(
        dqn=dict(total_steps=600_000, buffer_size=300_000), env=dict(n_envs=16), worlds=10
    ),
}
FLAT_PRESETS: dict[str, dict[str, Any]] = {
    "ci": dict(
        algo=dict(
            total_steps=400, learning_starts=100, batch_size=16, buffer_size=1000, save_every=10**9
        ),
        hidden_small=True,
        env=dict(n_envs=4),
        worlds=1,
    ),
    # The continuous baseline takes the LL's TD3-style stabilisers in "default" (see ll_train).
    # 400k steps at 0.25 updates per step keeps each baseline near 30 minutes of one core here.
    "default": dict(
        algo=dict(total_steps=400_000, updates_per_env_step=0.25),
        ddpg=dict(twin_critics=True, target_noise=0.2),
        env=dict(n_envs=16),
        worlds=10,
    ),
    "paper": dict(
        algo=dict(total_steps=2_000_000, buffer_size=1_000_000), env=dict(n_envs=16), worlds=10
    ),
}


def flat_obs_scale(spec: Spec) -> torch.Tensor:
    """LL layout, but the target lies up to 10 m away instead of a subgoal within 2.8 m."""
    scale = ll_obs_scale(spec)
    scale[spec.lidar.policy_beams] = hl_obs_scale(spec, 0)[spec.lidar.policy_beams]
    return scale


def actor_policy(path: Path) -> Any:
    actor, _, _ = load_checkpoint(path)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        return actor(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).numpy()

    return act


def build_hl_env(
    method: str,
    preset: str,
    ll_checkpoint: Path,
    pew_checkpoint: Path | None,
    seed: int = 0,
    spec: Spec = DEFAULT_SPEC,
    pew_source: str = "model",
) -> HLVecEnv:
    """The HL training env of a method: its worlds, perception and frozen LL policy (a Ray
    rollout actor calls this too, to build its own)."""
    _, state = HL_METHODS[method]
    p = HL_PRESETS[preset]
    worlds = load_nav_worlds(policy_world_seeds(p["worlds"]), spec)
    perception: Any = NoPerception()
    if state in ("pew", "lidar-rgb"):
        if state == "pew" and pew_source == "labels":
            perception = PewLabelPerception(worlds, spec)
        else:
            if pew_checkpoint is None:
                raise ValueError(f"{method} needs a PEW checkpoint (--pew)")
            # An .onnx path is the exported model: 2.5-3.9x faster per image than torch.
            perception = model_perception(state, pew_checkpoint, worlds, spec)
    env_cfg = HLEnvConfig(**{**p["env"], "world_seeds": tuple(w.world.seed for w in worlds)})
    return HLVecEnv(env_cfg, actor_policy(ll_checkpoint), perception, spec, seed, worlds)


def train_hl(
    method: str,
    preset: str,
    ll_checkpoint: Path,
    pew_checkpoint: Path | None,
    out: str | None = None,
    seed: int = 0,
    spec: Spec = DEFAULT_SPEC,
    pew_source: str = "model",
    progress: bool = True,
    collect: Any = None,
) -> Path:
    """``collect`` (a ``ray_collect.CollectConfig``): collect with Ray rollout actors."""
    role, state = HL_METHODS[method]
    p = HL_PRESETS[preset]

    def make_cfg(perception_dim: int) -> tuple[DQNConfig, torch.Tensor]:
        extra_dim = {"pew": None, "lidar": 0}.get(state, perception_dim)
        net_extra = {"rgb_features": perception_dim} if state == "lidar-rgb" else {}
        cfg = DQNConfig(
            **{
                "out": out or f"runs/{method}",
                "role": role,
                "seed": seed,
                "net_extra": net_extra,
                **p["dqn"],
            }
        )
        return cfg, hl_obs_scale(spec, extra_dim)

    factory = functools.partial(
        build_hl_env,
        method,
        preset,
        ll_checkpoint,
        pew_checkpoint,
        spec=spec,
        pew_source=pew_source,
    )
    n_actions = spec.subgoals.n_actions
    if collect is not None:
        from training.dqn import DQNLearner
        from training.ray_collect import train_on_ray

        def learner(info: dict[str, Any]) -> DQNLearner:
            cfg, scale = make_cfg(info["perception_dim"])
            return DQNLearner(cfg, spec, scale, n_actions)

        return train_on_ray("dqn", factory, learner, collect, progress=progress)
    env = factory(seed=seed)
    cfg, scale = make_cfg(env.perception.dim)
    return train_dqn(cfg, env, spec, scale, n_actions, progress=progress)


def _flat_env(preset: str, mode: str, spec: Spec = DEFAULT_SPEC, seed: int = 0) -> FlatNavVecEnv:
    p = FLAT_PRESETS[preset]
    seeds = policy_world_seeds(p["worlds"])
    env_cfg = FlatEnvConfig(**{**p["env"], "world_seeds": seeds, "action_mode": mode})
    return FlatNavVecEnv(env_cfg, spec, seed)


def train_flat(
    method: str,
    preset: str,
    out: str | None = None,
    seed: int = 0,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    collect: Any = None,
) -> Path:
    """``collect`` (a ``ray_collect.CollectConfig``): collect with Ray rollout actors."""
    mode = FLAT_METHODS[method]
    p = FLAT_PRESETS[preset]
    factory = functools.partial(_flat_env, preset, mode, spec)
    common = {"out": out or f"runs/{method}", "role": method, "seed": seed, **p["algo"]}
    if mode == "continuous":
        ddpg_cfg = DDPGConfig(
            **common, **p.get("ddpg", {}), hidden=32 if p.get("hidden_small") else 256
        )
        if collect is not None:
            from training.ddpg import DDPGLearner
            from training.ray_collect import train_on_ray

            def ddpg_learner(info: dict[str, Any]) -> DDPGLearner:
                return DDPGLearner(ddpg_cfg, spec, flat_obs_scale(spec), info["obs_dim"])

            return train_on_ray("ddpg", factory, ddpg_learner, collect, progress=progress)
        env = factory(seed=seed)
        return train_ddpg(ddpg_cfg, env, spec, flat_obs_scale(spec), progress=progress)
    fields = {f.name for f in dataclasses.fields(DQNConfig)}
    cfg = DQNConfig(
        **{k: v for k, v in common.items() if k in fields},
        double=True,
        hidden=(32, 16) if p.get("hidden_small") else (512, 256),
    )
    if collect is not None:
        from training.dqn import DQNLearner
        from training.ray_collect import train_on_ray

        def dqn_learner(info: dict[str, Any]) -> DQNLearner:
            return DQNLearner(cfg, spec, hl_obs_scale(spec, 0), info["n_actions"])

        return train_on_ray("dqn", factory, dqn_learner, collect, progress=progress)
    env = factory(seed=seed)
    return train_dqn(cfg, env, spec, hl_obs_scale(spec, 0), env.n_actions, progress=progress)

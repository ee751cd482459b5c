"""``pew-nav train ll``: the low-level DDPG policy on the LL task (paper III-C, IV-A)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from training.envs.ll import LLEnvConfig, LLVecEnv
from training.nets.policy import ll_obs_scale
from training.presets import LL_PRESETS as PRESETS
from training.rl.ddpg import DDPGConfig, train
from training.worlds.slots import Worlds


@dataclass
class LLTrainConfig:
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    env: LLEnvConfig = field(default_factory=LLEnvConfig)
    worlds: Worlds = field(default_factory=Worlds)


def resolve(preset: str, out: str | None = None, seed: int | None = None) -> LLTrainConfig:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    p = PRESETS[preset]
    ddpg = dataclasses.replace(p.ddpg, out=out or "runs/ll", role="ll")
    if seed is not None:
        ddpg.seed = seed
    env = dataclasses.replace(p.env, sequence_episodes=p.worlds.sequence_episodes)
    return LLTrainConfig(ddpg, env, p.worlds)


def run(
    cfg: LLTrainConfig, spec: Spec = DEFAULT_SPEC, progress: bool = True, collect: Any = None
) -> Path:
    """``collect`` (a ``ray_collect.CollectConfig``): collect with Ray rollout actors."""
    if collect is not None:
        import functools

        from training.cluster.collect import train_on_ray
        from training.rl.ddpg import DDPGLearner

        def learner(info: dict[str, Any]) -> DDPGLearner:
            return DDPGLearner(cfg.ddpg, spec, ll_obs_scale(spec), info["obs_dim"])

        factory = functools.partial(_ll_env, cfg, spec)
        return train_on_ray("ddpg", factory, learner, collect, progress=progress)
    env = _ll_env(cfg, spec, cfg.ddpg.seed)
    try:
        return train(cfg.ddpg, env, spec, ll_obs_scale(spec), progress=progress)
    finally:
        env.close()


def _ll_env(cfg: LLTrainConfig, spec: Spec, seed: int = 0) -> LLVecEnv:
    worlds, stream = cfg.worlds.build(cfg.env.n_envs, spec, seed)
    env_cfg = dataclasses.replace(cfg.env, world_seeds=tuple(w.world.seed for w in worlds))
    return LLVecEnv(env_cfg, spec, seed, worlds, stream)

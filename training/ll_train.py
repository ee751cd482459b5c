"""``pew-nav train ll``: the low-level DDPG policy on the LL task (paper III-C, IV-A)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from training.envs.ll import LLEnvConfig, LLVecEnv
from training.nets.policy import ll_obs_scale
from training.presets import LL_PRESETS as PRESETS
from training.rl.ddpg import DDPGConfig, DDPGLearner
from training.rl.off_policy import Collection, EnvInfo, local_collector, train_off_policy
from training.worlds.slots import Worlds


@dataclass
class LLTrainConfig:
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    env: LLEnvConfig = field(default_factory=LLEnvConfig)
    worlds: Worlds = field(default_factory=Worlds)


def resolve(preset: str, out: str | None = None, seed: int | None = None) -> LLTrainConfig:
    """The preset resolved into a run: ``out`` None is ``runs/ll``, ``seed`` None the preset's."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    p = PRESETS[preset]
    ddpg = dataclasses.replace(
        p.ddpg,
        out="runs/ll" if out is None else out,
        role="ll",
        seed=p.ddpg.seed if seed is None else seed,
    )
    env = dataclasses.replace(p.env, sequence_episodes=p.worlds.sequence_episodes)
    return LLTrainConfig(ddpg, env, p.worlds)


def run(
    cfg: LLTrainConfig,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    collect: Collection = local_collector,
) -> Path:
    """Train the LL; returns its checkpoint."""

    def learner(info: EnvInfo) -> DDPGLearner:
        return DDPGLearner(cfg.ddpg, spec, ll_obs_scale(spec), info["obs_dim"])

    with collect(functools.partial(_ll_env, cfg, spec), cfg.ddpg.seed) as collector:
        return train_off_policy(learner, collector, progress)


def _ll_env(cfg: LLTrainConfig, spec: Spec, seed: int = 0) -> LLVecEnv:
    worlds, stream = cfg.worlds.build(cfg.env.n_envs, spec, seed)
    env_cfg = dataclasses.replace(cfg.env, world_seeds=tuple(w.world.seed for w in worlds))
    return LLVecEnv(env_cfg, spec, seed, worlds, stream)

"""``pew-nav train ll``: the low-level DDPG policy on the LL task (paper III-C, IV-A)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pew_runtime.spec import DEFAULT_SPEC, Spec
from training.ddpg import DDPGConfig, train
from training.ll_env import LLEnvConfig, LLVecEnv
from training.nav_worlds import policy_world_seeds
from training.policy_nets import ll_obs_scale


@dataclass
class LLTrainConfig:
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    env: LLEnvConfig = field(default_factory=LLEnvConfig)


# The paper trains 1M steps of plain DDPG with 3x512 networks ("paper"). "default" is what the
# shipped LL uses: 256-wide networks (3x cheaper updates: 6.8 vs 20 ms per update here) and
# TD3's twin critics + target smoothing, because plain DDPG collapsed on this task (0.7 -> 0.27
# success between 50k and 89k steps). "ci" is a seconds-long smoke run.
PRESETS: dict[str, dict[str, Any]] = {
    "ci": dict(
        ddpg=dict(
            total_steps=600,
            hidden=32,
            learning_starts=200,
            batch_size=32,
            buffer_size=2000,
            save_every=10**9,
        ),
        env=dict(n_envs=4, world_seeds=policy_world_seeds(1)),
    ),
    "default": dict(
        # 200k steps: what the shipped LL trained (13 min here; 0.83 held-out subgoal success).
        ddpg=dict(total_steps=200_000, hidden=256, twin_critics=True, target_noise=0.2),
        env=dict(n_envs=16),
    ),
    "paper": dict(
        ddpg=dict(total_steps=1_000_000, hidden=512, buffer_size=1_000_000), env=dict(n_envs=16)
    ),
}


def resolve(preset: str, out: str | None = None, seed: int | None = None) -> LLTrainConfig:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    p = PRESETS[preset]
    ddpg = DDPGConfig(**{"out": "runs/ll", "role": "ll", **p["ddpg"]})
    env = LLEnvConfig(**p["env"])
    if out is not None:
        ddpg.out = out
    if seed is not None:
        ddpg.seed = seed
    return LLTrainConfig(ddpg, env)


def run(
    cfg: LLTrainConfig, spec: Spec = DEFAULT_SPEC, progress: bool = True, collect: Any = None
) -> Path:
    """``collect`` (a ``ray_collect.CollectConfig``): collect with Ray rollout actors."""
    if collect is not None:
        import functools

        from training.ddpg import DDPGLearner
        from training.ray_collect import train_on_ray

        def learner(info: dict[str, Any]) -> DDPGLearner:
            return DDPGLearner(cfg.ddpg, spec, ll_obs_scale(spec), info["obs_dim"])

        factory = functools.partial(LLVecEnv, cfg.env, spec)
        return train_on_ray("ddpg", factory, learner, collect, progress=progress)
    env = LLVecEnv(cfg.env, spec, seed=cfg.ddpg.seed)
    return train(cfg.ddpg, env, spec, ll_obs_scale(spec), progress=progress)

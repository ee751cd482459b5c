"""Register pew-nav's Gymnasium ids (``PewNav/LowLevel-v0`` ...) by entry-point name only, so
``import training`` stays light: the envs (``training.envs.gym_envs``) load on ``gym.make``."""

from __future__ import annotations

TASKS = ("LowLevel", "HighLevel", "FlatContinuous", "FlatDiscrete")
ENV_IDS = tuple(f"PewNav/{task}-v0" for task in TASKS)


def register_envs() -> None:
    """Register the four ids; idempotent (a second import neither warns nor re-registers)."""
    import gymnasium as gym

    for task, env_id in zip(TASKS, ENV_IDS, strict=True):
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="training.envs.gym_envs:PewNavEnv",
            vector_entry_point="training.envs.gym_envs:PewNavVectorEnv",
            kwargs={"task": task},
            # Episodes end by the tasks' own limits (max_steps, episode_time_s).
            max_episode_steps=None,
        )

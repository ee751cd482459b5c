"""pew-nav's tasks as registered Gymnasium environments, single and batched.

``import training`` registers (``training.envs.gym_register``, which imports nothing heavy):

============================  ===========================================  =================
id                            task                                         action
============================  ===========================================  =================
``PewNav/LowLevel-v0``        reach a nearby subgoal (paper III-C, eq. 7)  Box(-1, 1, (2,))
``PewNav/HighLevel-v0``       pick subgoals to a goal 2-10 m away; the     Discrete(23)
                              shipped LL drives (paper III-B, eq. 6)
``PewNav/FlatContinuous-v0``  drive to the goal with wheel speeds          Box(-1, 1, (2,))
``PewNav/FlatDiscrete-v0``    drive to the goal, 5 discrete actions        Discrete(5)
============================  ===========================================  =================

``gym.make(id, world=..., split=..., n_worlds=...)`` picks the worlds: ``world`` a test world's
name (``"test-a"``), a seed (``1234``) or a ROS map YAML path; else ``split="train"`` (the
``n_worlds`` worlds the shipped policies trained in) or ``split="test"`` (the three held-out
worlds). ``reset(seed=...)`` seeds the episode draws as Gymnasium expects.

``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` gives
:class:`PewNavVectorEnv`: the same task on the batched grid backend (N robots stepped in one
call, the way pew-nav trains), a ``gymnasium.vector.VectorEnv`` with same-step autoreset
(``info["final_obs"]`` and its mask ``info["_final_obs"]`` hold the observation that ended an
episode), for SB3, cleanrl or any Gymnasium-vector user.

HighLevel-v0 options: ``ll`` (an LL ONNX file; default the shipped ``models/ll.onnx``) and
``perception``: ``"none"`` (the Lidar + Target state, default: no camera), ``"labels"`` (the
true PEW values from the world's geometry, no model) or ``"pew"`` (the shipped PEW model on
pybullet renders; needs ``pew_model`` or ``models/pew_lite.onnx``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.splits import TEST_WORLDS
from training.envs.flat import DISCRETE_ACTIONS, FlatEnvConfig, FlatNavVecEnv
from training.envs.gym_register import TASKS
from training.envs.hl import HLEnvConfig, HLVecEnv
from training.envs.ll import LLEnvConfig, LLVecEnv, ll_observation_space
from training.envs.perception import NoPerception, PewLabelPerception, model_perception
from training.worlds.nav_worlds import NavWorld, policy_world_seeds

MODELS = Path(__file__).resolve().parents[2] / "models"  # the repository's models/
SPLITS = ("train", "test")


def nav_worlds(
    world: str | int | None = None,
    split: str = "train",
    n_worlds: int = 4,
    spec: Spec = DEFAULT_SPEC,
) -> list[NavWorld]:
    """The worlds of one env: ``world`` alone, or a split's."""
    if world is not None:
        return [NavWorld(load_world(world), spec)]
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if split == "test":
        return [NavWorld(load_world(name), spec) for name in TEST_WORLDS]
    if n_worlds < 1:
        raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
    return [NavWorld.from_seed(seed, spec) for seed in policy_world_seeds(n_worlds)]


def _onnx_ll_policy(path: str | Path, spec: Spec) -> Any:
    """An LL ONNX file as HLVecEnv's policy: observations -> actions in [-1, 1]."""
    from pew_runtime.contract.models import load_model

    model = load_model(path, "ll", spec)
    limit = spec.robot.max_wheel_speed

    def act(obs: np.ndarray) -> np.ndarray:
        wheels = model.run(obs=np.ascontiguousarray(obs, dtype=np.float32))["wheel_speeds"]
        return np.asarray(wheels, dtype=np.float64) / limit

    return act


def _box(low: list[np.ndarray], high: list[np.ndarray]) -> gym.spaces.Box:
    lo, hi = np.concatenate(low).astype(np.float32), np.concatenate(high).astype(np.float32)
    return gym.spaces.Box(lo, hi, dtype=np.float32)


def _goal_space(spec: Spec, extra: int = 0) -> gym.spaces.Box:
    """[policy beams in [0, 1] || goal distance, bearing || extra unbounded values]."""
    beams = spec.lidar.policy_beams
    return _box(
        [np.zeros(beams), [0.0, -np.pi], np.full(extra, -np.inf)],
        [np.ones(beams), [50.0, np.pi], np.full(extra, np.inf)],
    )


def make_backend(
    task: str,
    n_envs: int,
    *,
    world: str | int | None = None,
    split: str = "train",
    n_worlds: int = 4,
    spec: Spec = DEFAULT_SPEC,
    ll: str | Path | None = None,
    perception: str = "none",
    pew_model: str | Path | None = None,
    **config: Any,
) -> tuple[Any, gym.spaces.Space, gym.spaces.Space]:
    """The batched env of ``task`` with ``n_envs`` robots, its single observation and action
    spaces. ``config``: fields of the task's config (``max_steps``, ``distance_band``, ...)."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    worlds = nav_worlds(world, split, n_worlds, spec)
    seeds = tuple(w.world.seed or 0 for w in worlds)
    if task == "LowLevel":
        cfg_ll = LLEnvConfig(n_envs=n_envs, world_seeds=seeds, **config)
        env: Any = LLVecEnv(cfg_ll, spec, 0, worlds)
        return env, ll_observation_space(spec), gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    if task.startswith("Flat"):
        mode = "continuous" if task == "FlatContinuous" else "discrete"
        cfg = FlatEnvConfig(n_envs=n_envs, world_seeds=seeds, action_mode=mode, **config)
        env = FlatNavVecEnv(cfg, spec, 0, worlds)
        if mode == "continuous":
            return env, ll_observation_space(spec), gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        return env, _goal_space(spec), gym.spaces.Discrete(len(DISCRETE_ACTIONS))
    if perception == "none":
        percept: Any = NoPerception()
    elif perception == "labels":
        percept = PewLabelPerception(worlds, spec)
    elif perception == "pew":
        percept = model_perception("pew", pew_model or MODELS / "pew_lite.onnx", worlds, spec)
    else:
        raise ValueError(f"perception must be none, labels or pew, got {perception!r}")
    policy = _onnx_ll_policy(ll or MODELS / "ll.onnx", spec)
    cfg_hl = HLEnvConfig(n_envs=n_envs, world_seeds=seeds, **config)
    env = HLVecEnv(cfg_hl, policy, percept, spec, 0, worlds)
    extra = env.obs_dim - spec.lidar.policy_beams - 2
    return env, _goal_space(spec, extra), gym.spaces.Discrete(spec.subgoals.n_actions)


class PewNavEnv(gym.Env):
    """One robot of a batched backend as a Gymnasium env (``gym.make("PewNav/...-v0")``)."""

    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium's convention)

    def __init__(self, task: str, **kwargs: Any) -> None:
        self._vec, self.observation_space, self.action_space = make_backend(task, 1, **kwargs)
        self._discrete = isinstance(self.action_space, gym.spaces.Discrete)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._vec.rng = self.np_random  # episode draws follow Gymnasium's seeding
        return self._vec.reset()[0], {}

    def step(self, action: Any):
        a = np.asarray([int(action)]) if self._discrete else np.asarray(action, np.float64)[None]
        obs, reward, term, trunc, info = self._vec.step(a)
        if "final_obs" in info:  # the observation that ended the episode, not the restart's
            obs = info["final_obs"]
        out = {k: _item(v) for k, v in info.items() if k in ("arrived", "collided", "outcome")}
        return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), out

    def close(self) -> None:
        closer = getattr(getattr(self._vec, "perception", None), "close", None)
        if closer is not None:
            closer()


def _item(value: Any) -> Any:
    value = np.asarray(value)[0]
    return value.item() if hasattr(value, "item") else value


class PewNavVectorEnv(VectorEnv):
    """``num_envs`` robots on the batched backend, stepped in one call; same-step autoreset."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(self, task: str, num_envs: int = 16, **kwargs: Any) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self._vec, obs_space, act_space = make_backend(task, num_envs, **kwargs)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = obs_space, act_space
        self.observation_space = gym.vector.utils.batch_space(obs_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(act_space, num_envs)
        self._discrete = isinstance(act_space, gym.spaces.Discrete)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random, _ = gym.utils.seeding.np_random(seed)
            self._vec.rng = self._np_random
        return self._vec.reset(), {}

    def step(self, actions: Any):
        a = np.asarray(actions, np.int64 if self._discrete else np.float64)
        obs, reward, term, trunc, info = self._vec.step(a)
        out: dict[str, Any] = {}
        for key in ("arrived", "collided", "outcome"):
            if key in info:
                out[key] = np.asarray(info[key])
                out[f"_{key}"] = np.ones(self.num_envs, dtype=bool)
        done = info.get("done_idx")
        if done is not None and len(done):
            final = np.zeros_like(obs)
            final[done] = info["final_obs"]
            mask = np.zeros(self.num_envs, dtype=bool)
            mask[done] = True
            out["final_obs"], out["_final_obs"] = final, mask
        return obs, reward.astype(np.float64), term, trunc, out

    def close_extras(self, **kwargs: Any) -> None:
        closer = getattr(getattr(self._vec, "perception", None), "close", None)
        if closer is not None:
            closer()

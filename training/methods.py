"""``pew-nav train METHOD``: the paper's method, its baselines and its ablations, by name.

* ``pew-hrl``      HL DQN with PEW + the LL DDPG (the paper's method);
* ``hl-lidar``     ablation: HL without PEW (Lidar + Target);
* ``hl-lidar-rgb`` ablation: HL with ResNet18 RGB features (the PEW model's encoder, frozen);
* ``ddpg-flat``    baseline, Tai et al. 2017: flat DDPG to the final target;
* ``ddqn-discrete`` baseline, Marchesini & Farinelli 2020: Double DQN over 5 discrete actions;
* ``hl-oracle``    experiment: the paper's HL fed ground-truth PEW (an upper bound for PEW).

Presets (budgets, networks, worlds) live in :mod:`training.presets`.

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

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from training.envs.flat import FlatNavVecEnv
from training.envs.hl import HLVecEnv
from training.envs.perception import NoPerception, PewLabelPerception, model_perception
from training.nets.checkpoint import load_checkpoint
from training.nets.fast_policy import CompiledMLP, NumpyMLP
from training.nets.policy import hl_obs_scale, ll_obs_scale
from training.presets import FLAT_PRESETS, HL_PRESETS
from training.rl.ddpg import train as train_ddpg
from training.rl.dqn import DQNConfig
from training.rl.dqn import train as train_dqn

HL_METHODS = {
    "pew-hrl": ("hl", "pew"),
    "hl-lidar": ("hl-lidar", "lidar"),
    "hl-lidar-rgb": ("hl-lidar-rgb", "lidar-rgb"),
    # The oracle: the paper's HL fed ground-truth PEW (no model error). An upper bound for what
    # a better PEW model could give; nothing a robot can run.
    "hl-oracle": ("hl", "pew-labels"),
}
FLAT_METHODS = {"ddpg-flat": "continuous", "ddqn-discrete": "discrete"}
METHODS = (*HL_METHODS, *FLAT_METHODS)


def flat_obs_scale(spec: Spec) -> torch.Tensor:
    """LL layout, but the target lies up to 10 m away instead of a subgoal within 2.8 m."""
    scale = ll_obs_scale(spec)
    scale[spec.lidar.policy_beams] = hl_obs_scale(spec, 0)[spec.lidar.policy_beams]
    return scale


def actor_policy(path: Path, compiled: bool = False) -> Any:
    """A DDPG checkpoint's actor as a numpy function (obs -> actions), for env rollouts;
    ``compiled``: a :class:`CompiledMLP`, which also makes the HL env run its compiled loop."""
    actor, _, _ = load_checkpoint(path)
    return CompiledMLP(actor) if compiled else NumpyMLP(actor)


def shielded_policy(policy: Any, spec: Spec, params: dict[str, Any]) -> Any:
    """A continuous policy (LL observations -> actions in [-1, 1]) whose wheel commands pass
    DWA's admissibility check first: a command whose arc would come within the margin of a
    lidar point is swapped for the nearest admissible one."""
    from pew_runtime.contract.dwa import DWAConfig, DWAController

    ctrl = DWAController(spec, DWAConfig.from_dict(params))
    top = spec.robot.max_wheel_speed

    def act(obs: np.ndarray) -> np.ndarray:
        wheels = np.clip(policy(obs), -1.0, 1.0) * top
        return ctrl.shield(obs, wheels) / top

    return act


def build_hl_env(
    method: str,
    preset: str,
    ll_checkpoint: Path,
    pew_checkpoint: Path | None,
    seed: int = 0,
    spec: Spec = DEFAULT_SPEC,
    pew_source: str = "model",
    camera: str = "raycast",
    shield: bool = False,
    compiled: bool = True,
) -> HLVecEnv:
    """The HL training env of a method: its worlds, perception and frozen LL policy (a Ray
    rollout actor calls this too, to build its own). ``camera``: ``training.envs.perception``'s
    renderer for the image input (``raycast``, pixel for pixel pybullet's at a few percent of
    the cost, or ``pybullet``). ``shield``: the LL's commands pass DWA's admissibility check
    (DWA's default parameters), as ``navigation.shield`` runs them on the robot. ``compiled``:
    the LL as a CompiledMLP, so the env runs its subgoals in one numba call per decision
    (training.envs.hl_rollout; its LL actions differ from numpy's by float32 rounding); False
    keeps the numpy LL and the env's Python loop, as evaluation runs them."""
    _, state = HL_METHODS[method]
    p = HL_PRESETS[preset]
    if state in ("pew", "lidar-rgb") and pew_checkpoint is None and pew_source != "labels":
        raise ValueError(f"{method} needs a PEW checkpoint (--pew)")
    ll = actor_policy(ll_checkpoint, compiled and not shield)  # before the worlds: fail fast
    if shield:
        ll = shielded_policy(ll, spec, {})
    slots = p.worlds.slots(p.env.n_envs, spec, seed)
    perception: Any = NoPerception()
    if state == "pew-labels" or (state == "pew" and pew_source == "labels"):
        perception = PewLabelPerception(slots.worlds, spec)
    elif state in ("pew", "lidar-rgb"):
        assert pew_checkpoint is not None
        # An .onnx path is the exported model: 2.5-3.9x faster per image than torch.
        perception = model_perception(state, pew_checkpoint, slots.worlds, spec, camera)
    # No geodesics: a Dijkstra per episode for an SPL training never reads.
    env_cfg = dataclasses.replace(p.env, geodesics=False)
    return HLVecEnv(env_cfg, ll, perception, spec, seed, slots=slots)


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
    no_turn_back: bool = False,
    double: bool = False,
    init: Path | None = None,
    shield: bool = False,
) -> Path:
    """``collect`` (a ``ray_collect.CollectConfig``): collect with Ray rollout actors.
    ``shield``: train over the LL as ``navigation.shield`` runs it (recorded in the checkpoint).
    ``no_turn_back``: train under ``navigation.turn_back_mask`` (recorded in the checkpoint).
    ``double``: Double DQN targets. ``init``: a checkpoint of this method whose Q-network
    starts the run (``DQNConfig.init_from``; the fine-tuning presets need one)."""
    role, state = HL_METHODS[method]
    p = HL_PRESETS[preset]
    if p.needs_init and init is None:
        raise ValueError(f"preset {preset} fine-tunes a trained HL: give --init CHECKPOINT")
    if init is not None and not Path(init).exists():
        raise FileNotFoundError(f"no checkpoint at {init} (--init)")

    def make_cfg(perception_dim: int) -> tuple[DQNConfig, torch.Tensor]:
        extra_dim = {"pew": None, "pew-labels": None, "lidar": 0}.get(state, perception_dim)
        net_extra = {"rgb_features": perception_dim} if state == "lidar-rgb" else {}
        cfg = dataclasses.replace(
            p.dqn,
            out=out or f"runs/{method}",
            role=role,
            seed=seed,
            net_extra=net_extra,
            no_turn_back=no_turn_back or p.dqn.no_turn_back,
            double=double or p.dqn.double,
            init_from=str(init) if init is not None else p.dqn.init_from,
            shield=shield or p.dqn.shield,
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
        shield=shield or p.dqn.shield,
    )
    n_actions = spec.subgoals.n_actions
    if collect is not None and no_turn_back:
        raise ValueError("--no-turn-back is not supported with --ray (the actors act unmasked)")
    if collect is not None:
        from training.cluster.collect import train_on_ray
        from training.rl.dqn import DQNLearner

        def learner(info: dict[str, Any]) -> DQNLearner:
            cfg, scale = make_cfg(info["perception_dim"])
            return DQNLearner(cfg, spec, scale, n_actions)

        return train_on_ray("dqn", factory, learner, collect, progress=progress)
    env = factory(seed=seed)
    try:
        cfg, scale = make_cfg(env.perception.dim)
        return train_dqn(cfg, env, spec, scale, n_actions, progress=progress)
    finally:
        env.close()


def _flat_env(
    preset: str,
    mode: str,
    spec: Spec = DEFAULT_SPEC,
    seed: int = 0,
    reward: dict[str, float] | None = None,
) -> FlatNavVecEnv:
    p = FLAT_PRESETS[preset]
    worlds, stream = p.worlds.build(p.env.n_envs, spec, seed)
    env_cfg = dataclasses.replace(
        p.env,
        world_seeds=tuple(w.world.seed for w in worlds),
        action_mode=mode,
        sequence_episodes=p.worlds.sequence_episodes,
        geodesics=False,  # as in build_hl_env
        **(reward or {}),
    )
    return FlatNavVecEnv(env_cfg, spec, seed, worlds, stream)


def train_flat(
    method: str,
    preset: str,
    out: str | None = None,
    seed: int = 0,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    collect: Any = None,
    reward: dict[str, float] | None = None,
) -> Path:
    """``collect`` (a ``ray_collect.CollectConfig``): collect with Ray rollout actors.
    ``reward``: FlatEnvConfig reward fields to override (``flat_env.parse_reward``); the
    checkpoint records the reward it trained on."""
    mode = FLAT_METHODS[method]
    p = FLAT_PRESETS[preset]
    factory = functools.partial(_flat_env, preset, mode, spec, reward=reward)
    common = {"out": out or f"runs/{method}", "role": method, "seed": seed}
    if mode == "continuous":
        ddpg_cfg = dataclasses.replace(p.ddpg, **common)
        if collect is not None:
            from training.cluster.collect import train_on_ray
            from training.rl.ddpg import DDPGLearner

            def ddpg_learner(info: dict[str, Any]) -> DDPGLearner:
                return DDPGLearner(ddpg_cfg, spec, flat_obs_scale(spec), info["obs_dim"])

            return train_on_ray("ddpg", factory, ddpg_learner, collect, progress=progress)
        env = factory(seed=seed)
        try:
            return train_ddpg(ddpg_cfg, env, spec, flat_obs_scale(spec), progress=progress)
        finally:
            env.close()
    cfg = dataclasses.replace(p.dqn, **common)
    if collect is not None:
        from training.cluster.collect import train_on_ray
        from training.rl.dqn import DQNLearner

        def dqn_learner(info: dict[str, Any]) -> DQNLearner:
            return DQNLearner(cfg, spec, hl_obs_scale(spec, 0), info["n_actions"])

        return train_on_ray("dqn", factory, dqn_learner, collect, progress=progress)
    env = factory(seed=seed)
    try:
        return train_dqn(cfg, env, spec, hl_obs_scale(spec, 0), env.n_actions, progress=progress)
    finally:
        env.close()

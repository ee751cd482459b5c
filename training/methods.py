"""``pew-nav train METHOD``: the paper's method, its baselines and its ablations, by name.

* ``pew-hrl``      HL DQN with PEW + the LL DDPG (the paper's method);
* ``hl-lidar``     ablation: HL without PEW (Lidar + Target);
* ``hl-lidar-rgb`` ablation: HL with ResNet18 RGB features (the PEW model's encoder, frozen);
* ``ddpg-flat``    baseline, Tai et al. 2017: flat DDPG to the final target;
* ``ddqn-discrete`` baseline, Marchesini & Farinelli 2020: Double DQN over 5 discrete actions;
* ``hl-oracle``    experiment: the paper's HL fed ground-truth PEW (an upper bound for PEW).

Presets (budgets, networks, worlds) live in :mod:`training.presets`. A run is one typed
config, resolved from its preset and flags in one place (:func:`hl_config`,
:func:`flat_config`), and the trainer takes that config and a ``collect``
(:data:`training.rl.off_policy.Collection`: in this process by default; the CLI passes the Ray
one for ``--ray``).

The HL methods need a trained LL checkpoint (``pew-nav train ll``) and, for ``pew-hrl`` and
``hl-lidar-rgb``, a trained PEW checkpoint (``pew-nav train pew``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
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
from training.rl.ddpg import DDPGConfig, DDPGLearner
from training.rl.dqn import DQNConfig, DQNLearner
from training.rl.off_policy import Collection, EnvInfo, local_collector, train_off_policy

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


@dataclass(frozen=True)
class HLTrainConfig:
    """One HL run (``pew-nav train pew-hrl|hl-lidar|hl-lidar-rgb|hl-oracle``), as
    :func:`hl_config` resolves it: all the trainer reads. ``dqn`` is the preset's DQN config
    with the run's directory, role, seed and switches in it (``shield`` there also picks the
    env's LL); ``preset`` names the env and worlds."""

    method: str
    preset: str
    dqn: DQNConfig
    ll_checkpoint: Path
    pew_checkpoint: Path | None
    pew_source: str = "model"


def hl_config(
    method: str,
    preset: str,
    ll_checkpoint: Path,
    pew_checkpoint: Path | None,
    *,
    out: str | None = None,
    seed: int = 0,
    pew_source: str = "model",
    no_turn_back: bool | None = None,
    double: bool | None = None,
    shield: bool | None = None,
    init: Path | None = None,
) -> HLTrainConfig:
    """The preset resolved into a run: ``out`` None is ``runs/METHOD``; a switch left None
    keeps the preset's setting. ``no_turn_back``: train under ``navigation.turn_back_mask``;
    ``double``: Double DQN targets; ``shield``: over the LL as ``navigation.shield`` runs it
    (each recorded in the checkpoint); ``init``: a checkpoint of this method whose Q-network
    starts the run (``DQNConfig.init_from``; the fine-tuning presets need one)."""
    role, _ = HL_METHODS[method]
    switches = {"no_turn_back": no_turn_back, "double": double, "shield": shield}
    switches["init_from"] = None if init is None else str(init)
    dqn = dataclasses.replace(
        HL_PRESETS[preset].dqn,
        out=f"runs/{method}" if out is None else out,
        role=role,
        seed=seed,
        **{name: value for name, value in switches.items() if value is not None},
    )
    return HLTrainConfig(method, preset, dqn, ll_checkpoint, pew_checkpoint, pew_source)


def train_hl(
    cfg: HLTrainConfig,
    spec: Spec = DEFAULT_SPEC,
    collect: Collection = local_collector,
    progress: bool = True,
) -> Path:
    """Train an HL method; returns its checkpoint."""
    _, state = HL_METHODS[cfg.method]
    init = cfg.dqn.init_from
    if HL_PRESETS[cfg.preset].needs_init and not init:
        raise ValueError(f"preset {cfg.preset} fine-tunes a trained HL: give --init CHECKPOINT")
    if init and not Path(init).exists():
        raise FileNotFoundError(f"no checkpoint at {init} (--init)")
    factory = functools.partial(
        build_hl_env,
        cfg.method,
        cfg.preset,
        cfg.ll_checkpoint,
        cfg.pew_checkpoint,
        spec=spec,
        pew_source=cfg.pew_source,
        shield=cfg.dqn.shield,
    )

    def learner(info: EnvInfo) -> DQNLearner:
        perception_dim = info["perception_dim"]
        extra_dim = {"pew": None, "pew-labels": None, "lidar": 0}.get(state, perception_dim)
        net_extra = {"rgb_features": perception_dim} if state == "lidar-rgb" else {}
        dqn = dataclasses.replace(cfg.dqn, net_extra=net_extra)
        return DQNLearner(dqn, spec, hl_obs_scale(spec, extra_dim), spec.subgoals.n_actions)

    with collect(factory, cfg.dqn.seed) as collector:
        return train_off_policy(learner, collector, progress)


def _flat_env(
    preset: str,
    mode: str,
    spec: Spec = DEFAULT_SPEC,
    seed: int = 0,
    reward: Mapping[str, float] | None = None,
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


@dataclass(frozen=True)
class FlatTrainConfig:
    """One flat baseline's run (``pew-nav train ddpg-flat|ddqn-discrete``), as
    :func:`flat_config` resolves it: ``algo`` is the preset's DDPG (ddpg-flat) or DQN
    (ddqn-discrete) config with the run's directory, role and seed in it; ``reward``: the
    FlatEnvConfig reward fields to override (``flat.parse_reward``; the checkpoint records the
    reward it trained on)."""

    method: str
    preset: str
    algo: DDPGConfig | DQNConfig
    reward: Mapping[str, float] = field(default_factory=dict)


def flat_config(
    method: str,
    preset: str,
    *,
    out: str | None = None,
    seed: int = 0,
    reward: Mapping[str, float] | None = None,
) -> FlatTrainConfig:
    """The preset resolved into a run: ``out`` None is ``runs/METHOD``; ``reward`` None keeps
    the preset's reward."""
    p = FLAT_PRESETS[preset]
    base = p.ddpg if FLAT_METHODS[method] == "continuous" else p.dqn
    run = {"out": f"runs/{method}" if out is None else out, "role": method, "seed": seed}
    algo = dataclasses.replace(base, **run)  # type: ignore[type-var]
    return FlatTrainConfig(method, preset, algo, {} if reward is None else dict(reward))


def train_flat(
    cfg: FlatTrainConfig,
    spec: Spec = DEFAULT_SPEC,
    collect: Collection = local_collector,
    progress: bool = True,
) -> Path:
    """Train a flat baseline; returns its checkpoint."""
    mode = FLAT_METHODS[cfg.method]
    factory = functools.partial(_flat_env, cfg.preset, mode, spec, reward=dict(cfg.reward))
    algo = cfg.algo

    def learner(info: EnvInfo) -> DDPGLearner | DQNLearner:
        if isinstance(algo, DDPGConfig):
            return DDPGLearner(algo, spec, flat_obs_scale(spec), info["obs_dim"])
        return DQNLearner(algo, spec, hl_obs_scale(spec, 0), info["n_actions"])

    with collect(factory, algo.seed) as collector:
        return train_off_policy(learner, collector, progress)

"""Training presets as typed configs: each names a budget, its networks and where its worlds
come from, and ``--help`` prints what it changes from the config defaults.

Families, the same for every trainer:

* ``ci``: seconds-long smoke runs for the tests;
* ``fixed10``: the first shipped budgets, on ten fixed worlds side by side (the shipped LL
  and flat baselines; kept to measure what the stream changes);
* ``default``: the same budgets on a stream of fresh homes (``training.worlds.stream``);
* ``long``: ten times the HL's default budget, on the stream (issue 14's budget; the shipped
  HLs, trained with ``--no-turn-back``);
* ``paper``: the paper's algorithms and budgets on its ten worlds trained in turn (plain DDPG,
  no TD3 stabilisers or policy delay; DQN as in the paper).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sim_bridge.grid.actuation import ROBOT_RANGES
from training.envs.flat import FlatEnvConfig
from training.envs.hl import HLEnvConfig
from training.envs.ll import LLEnvConfig
from training.rl.ddpg import DDPGConfig
from training.rl.dqn import DQNConfig
from training.worlds.slots import Worlds
from training.worlds.stream import StreamConfig

STREAM = Worlds(fixed=0, stream=StreamConfig())
# Half the homes as a SLAM map shows them (sim_bridge.worlds.scanned_map): what a deployment loads.
SCAN_STREAM = Worlds(fixed=0, stream=StreamConfig(scan_share=0.5))
# The robust presets count a collision this near an occupied cell: the bridge's pybullet robot
# touches boxes in about half the poses 0-1 cm from the grid's cells and in none beyond
# (docs/runtime.md section 9, "On procgen-test").
CONTACT_MARGIN_M = 0.01


def changes(config: Any, prefix: str = "") -> list[str]:
    """``name=value`` for every field of a config dataclass that differs from its default."""
    default = type(config)()
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if f.name in ("out", "role", "seed", "world_seeds") or value == getattr(default, f.name):
            continue
        described = getattr(value, "describe", None)  # a nested config says itself in words
        out.append(described() if callable(described) else f"{prefix}{f.name}={value}")
    return out


def _describe(about: str, algo: list[str], env: Any, worlds: Worlds) -> str:
    return ", ".join([about, *algo, *changes(env), worlds.describe()])


@dataclass(frozen=True)
class HLPreset:
    about: str
    dqn: DQNConfig = field(default_factory=DQNConfig)
    env: HLEnvConfig = field(default_factory=HLEnvConfig)
    worlds: Worlds = field(default_factory=Worlds)
    needs_init: bool = False  # a fine-tuning preset: it starts from --init's weights

    def describe(self) -> str:
        return _describe(self.about, changes(self.dqn), self.env, self.worlds)


@dataclass(frozen=True)
class FlatPreset:
    about: str
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)  # ddpg-flat
    dqn: DQNConfig = field(default_factory=lambda: DQNConfig(double=True))  # ddqn-discrete
    env: FlatEnvConfig = field(default_factory=FlatEnvConfig)
    worlds: Worlds = field(default_factory=Worlds)

    def describe(self) -> str:
        parts = [f"ddpg-flat: {', '.join(changes(self.ddpg)) or 'defaults'}"]
        parts.append(f"ddqn-discrete: {', '.join(changes(self.dqn)) or 'defaults'}")
        return _describe(self.about, parts, self.env, self.worlds)


@dataclass(frozen=True)
class LLPreset:
    about: str
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    env: LLEnvConfig = field(default_factory=LLEnvConfig)
    worlds: Worlds = field(default_factory=Worlds)

    def describe(self) -> str:
        return _describe(self.about, changes(self.ddpg), self.env, self.worlds)


def typed_preset_help(presets: dict[str, Any]) -> str:
    """``--preset`` help written from the presets themselves, so it cannot drift from them."""
    listed = "; ".join(f"{k}: {p.describe()}" for k, p in presets.items())
    return f"presets -- {listed} (default: default)"


_CI_DQN = DQNConfig(
    total_steps=64,
    hidden=(32, 16),
    learning_starts=16,
    batch_size=16,
    buffer_size=500,
    save_every=10**9,
)
_HL_DEFAULT = DQNConfig(total_steps=40_000)
# Fine-tuning a trained HL (--init): no exploration ramp (a fresh 1.0 would unlearn it), a
# smaller step size, and a buffer filled by the policy itself before the first update.
_HL_FINETUNE = DQNConfig(
    total_steps=100_000, eps_start=0.05, eps_end=0.05, lr=1e-4, learning_starts=5_000
)
_ROBUST_HL_ENV = HLEnvConfig(actuation=ROBOT_RANGES, collision_margin_m=CONTACT_MARGIN_M)

# Budgets are HL decisions summed over the envs (the paper: 60,000 episodes, ~600k decisions).
HL_PRESETS: dict[str, HLPreset] = {
    "ci": HLPreset("smoke run", _CI_DQN, HLEnvConfig(n_envs=4), Worlds(fixed=1)),
    "fixed10": HLPreset("the first shipped HLs' budget", _HL_DEFAULT, HLEnvConfig(n_envs=16)),
    "default": HLPreset("that budget on the stream", _HL_DEFAULT, worlds=STREAM),
    "robust": HLPreset(
        "default, on a robot with randomised dynamics and a 1 cm contact margin",
        _HL_DEFAULT,
        _ROBUST_HL_ENV,
        STREAM,
    ),
    "finetune": HLPreset(
        "fine-tune --init's HL on the stream (the control for robust-finetune)",
        _HL_FINETUNE,
        worlds=STREAM,
        needs_init=True,
    ),
    "robust-finetune": HLPreset(
        "fine-tune --init's HL on the robust preset's robot and contact margin",
        _HL_FINETUNE,
        _ROBUST_HL_ENV,
        STREAM,
        needs_init=True,
    ),
    "scan-finetune": HLPreset(
        "fine-tune --init's HL on a stream with half its homes as SLAM maps",
        _HL_FINETUNE,
        worlds=SCAN_STREAM,
        needs_init=True,
    ),
    "long": HLPreset(
        "10x the default budget (the shipped HLs, with --no-turn-back)",
        DQNConfig(total_steps=400_000, buffer_size=300_000),
        worlds=STREAM,
    ),
    "paper": HLPreset(
        "the paper's budget",
        DQNConfig(total_steps=600_000, buffer_size=300_000),
        worlds=Worlds(fixed=10, sequence_episodes=6_000),
    ),
}

# Continuous: the LL's TD3-style stabilisers (see LL_PRESETS); 400k steps at 0.25 updates per
# step kept each baseline near 30 minutes of one core here.
_FLAT_DDPG = DDPGConfig(
    total_steps=400_000, updates_per_env_step=0.25, hidden=256, twin_critics=True, target_noise=0.2
)
_FLAT_DQN = DQNConfig(total_steps=400_000, updates_per_env_step=0.25, double=True)
FLAT_PRESETS: dict[str, FlatPreset] = {
    "ci": FlatPreset(
        "smoke run",
        DDPGConfig(
            total_steps=400,
            learning_starts=100,
            batch_size=16,
            buffer_size=1000,
            save_every=10**9,
            hidden=32,
        ),
        DQNConfig(
            total_steps=400,
            learning_starts=100,
            batch_size=16,
            buffer_size=1000,
            save_every=10**9,
            hidden=(32, 16),
            double=True,
        ),
        FlatEnvConfig(n_envs=4),
        Worlds(fixed=1),
    ),
    "fixed10": FlatPreset("the shipped baselines' budget", _FLAT_DDPG, _FLAT_DQN),
    "default": FlatPreset("the shipped budget on the stream", _FLAT_DDPG, _FLAT_DQN, worlds=STREAM),
    "robust": FlatPreset(
        "default, on a robot with randomised dynamics and a 1 cm contact margin",
        _FLAT_DDPG,
        _FLAT_DQN,
        FlatEnvConfig(actuation=ROBOT_RANGES, collision_margin_m=CONTACT_MARGIN_M),
        STREAM,
    ),
    "paper": FlatPreset(
        "plain DDPG / Double DQN, 2M steps",
        DDPGConfig(total_steps=2_000_000, buffer_size=1_000_000, hidden=512, policy_delay=1),
        DQNConfig(total_steps=2_000_000, buffer_size=1_000_000, double=True),
        worlds=Worlds(fixed=10, sequence_episodes=2_000),
    ),
}

# The paper trains 1M steps of plain DDPG with 3x512 networks ("paper"). The shipped LL uses
# 256-wide networks (3x cheaper updates: 6.8 vs 20 ms per update here) and TD3's twin critics +
# target smoothing, because plain DDPG collapsed on this task (0.7 -> 0.27 success between 50k
# and 89k steps).
_LL_DEFAULT = DDPGConfig(total_steps=200_000, hidden=256, twin_critics=True, target_noise=0.2)
LL_PRESETS: dict[str, LLPreset] = {
    "ci": LLPreset(
        "smoke run",
        DDPGConfig(
            total_steps=600,
            hidden=32,
            learning_starts=200,
            batch_size=32,
            buffer_size=2000,
            save_every=10**9,
        ),
        LLEnvConfig(n_envs=4),
        Worlds(fixed=1),
    ),
    "fixed10": LLPreset("the shipped LL (0.83 held-out subgoal success)", _LL_DEFAULT),
    "default": LLPreset("the shipped budget on the stream", _LL_DEFAULT, worlds=STREAM),
    # The LL is what meets the robot's dynamics: trained over ROBOT_RANGES (issue 14, item 7)
    "robust": LLPreset(
        "default, on a robot with randomised dynamics and a 1 cm contact margin",
        _LL_DEFAULT,
        LLEnvConfig(actuation=ROBOT_RANGES, collision_margin_m=CONTACT_MARGIN_M),
        STREAM,
    ),
    "scan": LLPreset(
        "default, on a stream with half its homes as SLAM maps",
        _LL_DEFAULT,
        worlds=SCAN_STREAM,
    ),
    "paper": LLPreset(
        "plain DDPG, 1M steps",
        DDPGConfig(total_steps=1_000_000, hidden=512, buffer_size=1_000_000, policy_delay=1),
        worlds=Worlds(fixed=10, sequence_episodes=20_000),
    ),
}

"""Policy networks (paper sections III-B-4 and III-C-3) with the input normalisation inside.

Observation vectors come from ``pew_runtime.contract.observation`` in physical units (beams already
in
[0, 1], distances in m, angles in rad, wheel speeds in rad/s). Each network starts with a fixed
:class:`ObsScale` built from the spec, so the exported graph normalises by itself and the
runtime never re-implements it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from pew_runtime.contract.spec import Spec

GOAL_DISTANCE_SCALE_M = 10.0  # the longest start-goal distance in the paper's tests
SUBGOAL_DISTANCE_SCALE_M = 3.0  # LL subgoals lie within a 4 m square around the robot


class ObsScale(nn.Module):
    """``x * scale``: fixed per-element scaling (a buffer, exported as a constant)."""

    def __init__(self, scale: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("scale", scale.to(torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale


def ll_obs_scale(spec: Spec) -> torch.Tensor:
    """``[beams || subgoal (m, rad) || wheel speeds]`` -> roughly [-1, 1]."""
    beams = torch.ones(spec.lidar.policy_beams)
    polar = torch.tensor([1.0 / SUBGOAL_DISTANCE_SCALE_M, 1.0 / math.pi])
    wheels = torch.full((2,), 1.0 / spec.robot.max_wheel_speed)
    return torch.cat([beams, polar, wheels])


def hl_obs_scale(spec: Spec, extra_dim: int | None = None) -> torch.Tensor:
    """``[beams || goal (m, rad) || extra]``; extra is the 45 PEW values (angles / pi) unless
    ``extra_dim`` says otherwise (0 for the Lidar+Target ablation, feature size for RGB)."""
    beams = torch.ones(spec.lidar.policy_beams)
    polar = torch.tensor([1.0 / GOAL_DISTANCE_SCALE_M, 1.0 / math.pi])
    if extra_dim is None:
        per_subgoal = torch.tensor([1.0, 1.0, 1.0, 1.0 / math.pi, 1.0 / math.pi])
        extra = per_subgoal.repeat(spec.subgoals.n_grid)
    else:
        extra = torch.ones(extra_dim)
    return torch.cat([beams, polar, extra])


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1]))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """DDPG actor: three ReLU layers (512 in the paper), tanh output in [-1, 1] per wheel."""

    def __init__(self, scale: torch.Tensor, hidden: int = 512, act_dim: int = 2) -> None:
        super().__init__()
        self.norm = ObsScale(scale)
        self.body = mlp([len(scale), hidden, hidden, hidden, act_dim], nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(self.norm(obs))


class Critic(nn.Module):
    """DDPG critic: 512 -> (512 + action) -> 512 -> 1, the action joining at the second layer.

    The output layer always runs in fp32, even under bf16 autocast: a bf16 Q-value carries only
    ~3 significant digits, and that rounding alone stopped DDPG from solving Pendulum-v1 here
    (returns stayed near -1400; fp32 reached -130 on the same budget).
    """

    def __init__(self, scale: torch.Tensor, hidden: int = 512, act_dim: int = 2) -> None:
        super().__init__()
        self.norm = ObsScale(scale)
        self.first = nn.Sequential(nn.Linear(len(scale), hidden), nn.ReLU())
        self.mid = nn.Sequential(nn.Linear(hidden + act_dim, hidden), nn.ReLU())
        self.head = nn.Linear(hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = self.first(self.norm(obs))
        h = self.mid(torch.cat([h, action.to(h.dtype)], dim=-1))
        with torch.autocast("cpu", enabled=False):
            return self.head(h.float()).squeeze(-1)


class QNet(nn.Module):
    """HL Q-network: 512 -> 256 -> n_actions, ReLU after the first layer only (III-B-4)."""

    def __init__(self, scale: torch.Tensor, n_actions: int, hidden: tuple[int, int] = (512, 256)):
        super().__init__()
        self.norm = ObsScale(scale)
        self.body = nn.Sequential(
            nn.Linear(len(scale), hidden[0]),
            nn.ReLU(),
            nn.Linear(hidden[0], hidden[1]),
            nn.Linear(hidden[1], n_actions),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(self.norm(obs))

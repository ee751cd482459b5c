"""Deployable wrappers: what goes into each ONNX graph on top of the trained network.

Input normalisation is already inside the networks (``ObsScale``, the PEW net's own scaling).
The wrappers add what the runtime would otherwise have to re-implement, and might get wrong:

* actors: ``tanh * max_wheel_speed`` -> ``wheel_speeds`` in rad/s;
* Q-networks: ``q_values`` plus the greedy ``action`` (int64 argmax, first maximum on ties,
  as both torch and ONNX ArgMax define it). The runtime acts on ``action``; ``q_values`` stay
  for diagnostics and for exploration schemes that need them;
* PEW: ``decode`` of the raw head -> ``pew`` ``[S, d1, d2, th1, th2]``;
* rgb-features: the PEW net's own RGB preprocessing and ResNet trunk, global-average-pooled.
"""

from __future__ import annotations

import torch
from torch import nn

from pew_runtime.contract.spec import Spec
from training.nets.pew import PewNet, PewOnly, decode


class WheelSpeedActor(nn.Module):
    def __init__(self, actor: nn.Module, max_wheel_speed: float) -> None:
        super().__init__()
        self.actor = actor
        self.register_buffer("max_wheel_speed", torch.tensor(float(max_wheel_speed)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs) * self.max_wheel_speed


class GreedyQ(nn.Module):
    def __init__(self, qnet: nn.Module) -> None:
        super().__init__()
        self.qnet = qnet

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.qnet(obs)
        return q, torch.argmax(q, dim=-1)


class DecodedPew(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, rgb: torch.Tensor, occupancy: torch.Tensor) -> torch.Tensor:
        return decode(self.net(rgb, occupancy))


class RgbFeatures(nn.Module):
    """(B, H, W, 3) uint8 -> (B, C): the hl-lidar-rgb ablation's RGB features.

    ``PewNet.rgb_features`` is the one definition (the PEW net's own RGB normalisation and
    ResNet trunk, global-average-pooled), shared with training; only that path is exported.
    """

    def __init__(self, pew: PewNet) -> None:
        super().__init__()
        self.pew = pew

    @property
    def out_features(self) -> int:
        return self.pew.resnet.out_channels

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.pew.rgb_features(rgb)


def pew_core(module: nn.Module) -> PewNet:
    """The PewNet inside a PEW checkpoint's module (unwrapping an input ablation)."""
    return module.net if isinstance(module, PewOnly) else module  # type: ignore[return-value]


def deployable(role: str, module: nn.Module, spec: Spec) -> nn.Module:
    """Wrap a checkpoint's network (from ``load_checkpoint``) for export as ``role``."""
    if role in ("ll", "ddpg-flat"):
        wrapped: nn.Module = WheelSpeedActor(module, spec.robot.max_wheel_speed)
    elif role in ("hl", "hl-lidar", "hl-lidar-rgb", "ddqn-discrete"):
        wrapped = GreedyQ(module)
    elif role == "pew":
        wrapped = DecodedPew(module)
    elif role == "rgb-features":
        wrapped = RgbFeatures(pew_core(module))
    else:
        raise ValueError(f"no export wrapper for role {role!r}")
    return wrapped.eval()

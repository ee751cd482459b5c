"""Helpers for tests that need torch (the training extra): tiny networks and fresh checkpoints."""

from __future__ import annotations

from pathlib import Path

import torch

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.nets.checkpoint import build_network, save_checkpoint
from training.nets.pew import PewNetConfig

TINY_PEW = PewNetConfig.preset("tiny").to_dict()


def make_checkpoint(directory: Path, role: str, net: dict, seed: int = 0, step: int = 7) -> Path:
    torch.manual_seed(seed)
    return save_checkpoint(
        directory / f"{role}.pt",
        role=role,
        model=build_network(role, DEFAULT_SPEC, net),
        net=net,
        spec=DEFAULT_SPEC,
        config={"seed": seed, "note": "fresh init"},
        step=step,
        wall_s=1.5,
    )

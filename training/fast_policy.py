"""Batch-1..64 inference of small torch MLPs in numpy, for rollouts inside the training envs.

The frozen LL runs 20 times per HL decision for every env; through torch eager each call cost
~3 ms here (per-op dispatch and thread hand-offs dominate at 16 rows), a third of an HL step.
The same float32 matmuls in numpy cost a tenth of that (``benchmarks/bench_hl_env.py``). The
observation scale is folded into the first layer's weights, so the arithmetic differs from torch
only by float32 rounding order (checked in tests/test_world_stream.py).
"""

from __future__ import annotations

import numpy as np
from torch import nn

from training.policy_nets import Actor, ObsScale


class NumpyMLP:
    """``x -> tanh|identity(W_n relu(... relu(W_1 (x * scale) + b_1)))`` in float32."""

    def __init__(self, module: nn.Module) -> None:
        scale: np.ndarray | None = None
        layers: list[tuple[np.ndarray, np.ndarray]] = []
        acts: list[str] = []
        for m in module.modules():
            if isinstance(m, ObsScale):
                scale = m.scale.detach().numpy().astype(np.float32)
            elif isinstance(m, nn.Linear):
                layers.append(
                    (
                        m.weight.detach().numpy().T.astype(np.float32).copy(),
                        m.bias.detach().numpy().astype(np.float32).copy(),
                    )
                )
            elif isinstance(m, (nn.ReLU, nn.Tanh)):
                acts.append(type(m).__name__)
            elif not isinstance(m, (nn.Sequential, Actor)) and list(m.children()) == []:
                raise TypeError(f"NumpyMLP cannot run {type(m).__name__}")
        if not layers:
            raise TypeError("NumpyMLP needs at least one Linear layer")
        if scale is not None:  # x * s @ W == x @ (s[:, None] * W)
            w0, b0 = layers[0]
            layers[0] = (w0 * scale[:, None], b0)
        self.layers = layers
        self.out_tanh = len(acts) == len(layers) and acts[-1] == "Tanh"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        last = len(self.layers) - 1
        for k, (w, b) in enumerate(self.layers):
            x = x @ w
            x += b
            if k < last:
                np.maximum(x, 0.0, out=x)
        return np.tanh(x) if self.out_tanh else x

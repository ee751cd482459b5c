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

from training.policy_nets import Actor, ObsScale, QNet


class NumpyMLP:
    """A torch module that is a chain ``ObsScale -> Linear/ReLU/Tanh ...`` (the Actor and the
    QNet: their ``forward`` applies their leaf modules in registration order), in float32."""

    def __init__(self, module: nn.Module) -> None:
        ops: list[tuple[str, np.ndarray | None, np.ndarray | None]] = []
        for _, m in module.named_modules(remove_duplicate=False):
            if isinstance(m, ObsScale):
                ops.append(("scale", m.scale.detach().numpy().astype(np.float32), None))
            elif isinstance(m, nn.Linear):
                w = m.weight.detach().numpy().T.astype(np.float32).copy()
                ops.append(("linear", w, m.bias.detach().numpy().astype(np.float32).copy()))
            elif isinstance(m, nn.ReLU):
                ops.append(("relu", None, None))
            elif isinstance(m, nn.Tanh):
                ops.append(("tanh", None, None))
            elif not isinstance(m, (nn.Sequential, Actor, QNet)):
                raise TypeError(f"NumpyMLP cannot run {type(m).__name__}")
        if not any(op == "linear" for op, _, _ in ops):
            raise TypeError("NumpyMLP needs at least one Linear layer")
        if len(ops) > 1 and ops[0][0] == "scale" and ops[1][0] == "linear":
            scale, (_, w, b) = ops[0][1], ops[1]
            assert scale is not None and w is not None
            ops[:2] = [("linear", w * scale[:, None], b)]  # x * s @ W == x @ (s[:, None] * W)
        self.ops = ops

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        for op, a, b in self.ops:
            if op == "linear":
                x = x @ a
                x += b
            elif op == "relu":
                np.maximum(x, 0.0, out=x)
            elif op == "tanh":
                x = np.tanh(x)
            else:
                x = x * a
        return x

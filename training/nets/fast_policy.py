"""Batch-1..64 inference of small torch MLPs in numpy, for rollouts inside the training envs.

The frozen LL runs 20 times per HL decision for every env; through torch eager each call cost
~3 ms here (per-op dispatch and thread hand-offs dominate at 16 rows), a third of an HL step.
The same float32 matmuls in numpy cost a tenth of that (``benchmarks/bench_hl_env.py``). The
observation scale is folded into the first layer's weights, so the arithmetic differs from torch
only by float32 rounding order (checked in tests/test_world_stream.py).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from torch import nn

from training.nets.policy import Actor, ObsScale, QNet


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


@nb.njit(cache=True)
def mlp_rows(
    x: np.ndarray, weights: nb.typed.List, biases: nb.typed.List, tanh_out: bool
) -> np.ndarray:
    """(m, in) float32 -> (m, out) float32 through Linear layers with ReLU between them (and
    tanh after the last one if ``tanh_out``). Row by row, each output a sum in input order: no
    BLAS, so the same bits on every CPU and inside other kernels (training.envs.hl_rollout)."""
    n_layers = len(weights)
    out = np.empty((x.shape[0], weights[n_layers - 1].shape[1]), dtype=np.float32)
    for r in range(x.shape[0]):
        h = x[r].copy()
        for layer in range(n_layers):
            w, b = weights[layer], biases[layer]
            nxt = b.copy()
            for i in range(w.shape[0]):
                hi = h[i]
                if hi != 0.0:  # after a ReLU most inputs are zero: their products add nothing
                    for j in range(w.shape[1]):
                        nxt[j] += hi * w[i, j]
            if layer < n_layers - 1:
                for j in range(nxt.shape[0]):
                    nxt[j] = max(nxt[j], np.float32(0.0))
            h = nxt
        for j in range(h.shape[0]):
            out[r, j] = math.tanh(h[j]) if tanh_out else h[j]
    return out


class CompiledMLP(NumpyMLP):
    """A :class:`NumpyMLP` of the shape ``Linear (ReLU Linear)* [Tanh]`` run by :func:`mlp_rows`.

    At the few rows an HL env's tick drives, numpy's per-call costs (four matmuls, bias adds,
    activations) outweigh the arithmetic; this is one compiled call, and the HL env's compiled
    rollout (training.envs.hl_rollout) runs the same function inside its tick loop, where it costs
    no call at all. At 16 rows numpy's BLAS is faster (``benchmarks/bench_hl_env.py``). Its
    sums run in another order than BLAS's, so actions differ from NumpyMLP's by float32
    rounding.
    """

    def __init__(self, module: nn.Module) -> None:
        super().__init__(module)
        kinds = [op for op, _, _ in self.ops]
        self.tanh_out = kinds[-1] == "tanh"
        body = kinds[:-1] if self.tanh_out else kinds
        if body[::2] != ["linear"] * len(body[::2]) or set(body[1::2]) - {"relu"}:
            raise TypeError(f"CompiledMLP runs Linear (ReLU Linear)* [Tanh], not {kinds}")
        if body[-1] != "linear":
            raise TypeError(f"CompiledMLP needs a Linear layer last (or before Tanh), not {kinds}")
        self.weights, self.biases = nb.typed.List(), nb.typed.List()
        for op, w, b in self.ops:
            if op == "linear":
                self.weights.append(np.ascontiguousarray(w, dtype=np.float32))
                self.biases.append(np.ascontiguousarray(b, dtype=np.float32))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1, self.weights[0].shape[0])
        return mlp_rows(x, self.weights, self.biases, self.tanh_out)

"""Checks every exported file passes: ONNX validity and onnxruntime-vs-torch parity.

Parity runs the saved file through ``pew_runtime.contract.models.load_model``, i.e. with the
runtime's own checks and session settings (full graph optimisation), on random and on real inputs.

How a difference is measured:

* PEW angles ``th1, th2`` live on a circle of period pi (an axis at 0 and one at pi - 1e-7 are
  the same axis, and ``decode`` wraps a value just below 0 to just below pi), so their error is
  the circular distance; every other output is the plain absolute difference.
* a file passes when every error is within ``tolerance * (1 + |torch's value|)``: float32
  rounding grows with the magnitude, and a Q-network's values of 20-300 differ by up to a few
  1e-4 between CPU models, which an absolute bound would call a failed export;
* ``action`` (argmax) must agree exactly, except where torch's two best Q-values are closer
  than the tolerance: there a different but equally good pick is a legitimate outcome of
  rounding, and the disagreement rate is reported.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from export.samples import batches
from pew_runtime.contract.models import LoadedModel, load_model
from pew_runtime.contract.spec import Spec

FP32_TOLERANCE = 1e-4
PEW_ANGLE_COLUMNS = (3, 4)
MIN_SAMPLES = 256


def check_model(model: onnx.ModelProto) -> None:
    """The ONNX checker with full checks plus strict shape inference; raises on any problem."""
    onnx.checker.check_model(model, full_check=True)
    onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)


def torch_outputs(
    module: nn.Module, inputs: dict[str, np.ndarray], names: list[str], batch: int = 64
) -> dict[str, np.ndarray]:
    parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
    with torch.inference_mode():
        for chunk in batches(inputs, batch):
            result = module(*(torch.from_numpy(v) for v in chunk.values()))
            result = result if isinstance(result, tuple) else (result,)
            for name, value in zip(names, result, strict=True):
                parts[name].append(value.numpy())
    return {n: np.concatenate(v) for n, v in parts.items()}


def ort_outputs(
    model: LoadedModel, inputs: dict[str, np.ndarray], batch: int = 64
) -> dict[str, np.ndarray]:
    parts: dict[str, list[np.ndarray]] = {}
    for chunk in batches(inputs, batch):
        for name, value in model.run(**chunk).items():
            parts.setdefault(name, []).append(value)
    return {n: np.concatenate(v) for n, v in parts.items()}


def abs_error(name: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise error between two outputs of the same name (circular for PEW angles)."""
    err = np.abs(a.astype(np.float64) - b.astype(np.float64))
    if name == "pew":
        ang = err[..., PEW_ANGLE_COLUMNS]
        err[..., PEW_ANGLE_COLUMNS] = np.minimum(ang, math.pi - ang)
    return err


@dataclass
class SetParity:
    n: int
    max_abs: float  # over every float output
    max_rel: float = 0.0  # max of |error| / (1 + |value|): what the tolerance bounds
    action_mismatch: int = 0  # argmax disagreements that are not near-ties
    action_near_ties: int = 0  # argmax disagreements where the top two Q-values nearly tie


@dataclass
class ParityReport:
    tolerance: float
    random: SetParity
    real: SetParity
    real_source: str
    notes: list[str] = field(default_factory=list)

    @property
    def max_abs(self) -> float:
        return max(self.random.max_abs, self.real.max_abs)

    @property
    def max_rel(self) -> float:
        return max(self.random.max_rel, self.real.max_rel)

    @property
    def ok(self) -> bool:
        return (
            self.max_rel <= self.tolerance
            and self.random.action_mismatch == 0
            and self.real.action_mismatch == 0
        )

    def to_dict(self) -> dict:
        out = asdict(self)
        out["max_abs"], out["max_rel"], out["ok"] = self.max_abs, self.max_rel, self.ok
        return out


def compare(ref: dict[str, np.ndarray], got: dict[str, np.ndarray], tolerance: float) -> SetParity:
    """Torch (``ref``) against onnxruntime (``got``) on one input set."""
    worst = worst_rel = 0.0
    for name, value in ref.items():
        if name != "action":
            err = abs_error(name, value, got[name])
            worst = max(worst, float(err.max(initial=0.0)))
            rel = err / (1.0 + np.abs(value.astype(np.float64)))
            worst_rel = max(worst_rel, float(rel.max(initial=0.0)))
    mismatch = ties = 0
    if "action" in ref:
        differ = ref["action"] != got["action"]
        top2 = np.sort(ref["q_values"], axis=-1)[:, -2:]
        near_tie = (top2[:, 1] - top2[:, 0]) <= tolerance
        ties = int((differ & near_tie).sum())
        mismatch = int((differ & ~near_tie).sum())
    n = len(next(iter(ref.values())))
    return SetParity(n, worst, worst_rel, mismatch, ties)


def parity(
    module: nn.Module,
    path: Path,
    role: str,
    spec: Spec,
    random: dict[str, np.ndarray],
    real: dict[str, np.ndarray],
    *,
    real_source: str,
    tolerance: float = FP32_TOLERANCE,
) -> ParityReport:
    """Parity of the saved file at ``path`` with the torch ``module`` it was exported from."""
    model = load_model(path, role, spec)
    names = model.output_names
    reports = []
    for inputs in (random, real):
        ref = torch_outputs(module, inputs, names)
        reports.append(compare(ref, ort_outputs(model, inputs), tolerance))
    return ParityReport(tolerance, reports[0], reports[1], real_source)

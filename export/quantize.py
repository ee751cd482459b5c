"""Static int8 quantization (onnxruntime.quantization) and how much it costs in accuracy.

Pipeline: ``quant_pre_process`` (shape inference + graph optimisation, as onnxruntime advises
before quantizing) -> ``quantize_static`` calibrated on real samples (QDQ by default,
per-channel weights, uint8 activations / int8 weights, which the x86 VNNI kernels run fastest)
-> the fp32 file's metadata with ``dtype = int8`` and a ``quantization`` record -> the same
ONNX checks as every export.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from export.metadata import get_metadata, set_metadata
from export.parity import abs_error, check_model, ort_outputs
from export.samples import batches
from pew_runtime.contract.models import META_PREFIX, LoadedModel

QUANTIZABLE = ("Conv", "MatMul", "Gemm")


@dataclass(frozen=True)
class QuantConfig:
    fmt: str = "qdq"  # "qdq" or "qoperator"
    per_channel: bool = True
    exclude_first_last: bool = False  # keep the first and last Conv/MatMul/Gemm in fp32
    method: str = "minmax"  # "minmax", "entropy" or "percentile"
    activations: str = "uint8"  # "uint8" or "int8"
    calibration_batch: int = 16

    def __post_init__(self) -> None:
        if self.fmt not in ("qdq", "qoperator"):
            raise ValueError(f"quantization format must be qdq or qoperator, got {self.fmt!r}")
        if self.method not in ("minmax", "entropy", "percentile"):
            raise ValueError(f"unknown calibration method {self.method!r}")
        if self.activations not in ("uint8", "int8"):
            raise ValueError(f"activations must be uint8 or int8, got {self.activations!r}")


class ArrayReader(CalibrationDataReader):
    """Feeds calibration batches from in-memory arrays."""

    def __init__(self, inputs: dict[str, np.ndarray], batch: int) -> None:
        self._chunks = batches(inputs, batch)
        self._iter: Iterator[dict[str, np.ndarray]] = iter(self._chunks)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._iter, None)

    def rewind(self) -> None:
        self._iter = iter(self._chunks)


def boundary_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the quantizable nodes next to the graph's inputs or outputs.

    "First" layers read a graph input through non-quantizable ops only (casts, scaling,
    pooling); "last" ones reach an output that way. These see the widest-ranged activations,
    so they are the usual candidates to keep in fp32.
    """
    graph = model.graph
    nodes = list(graph.node)
    for k, node in enumerate(nodes):
        if not node.name:
            node.name = f"{node.op_type}_{k}"
    producers = {out: n for n in nodes for out in n.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in nodes:
        for name in n.input:
            consumers.setdefault(name, []).append(n)

    def walk(starts: list[str], step: Any) -> set[str]:
        found, seen, todo = set(), set(), list(starts)
        while todo:
            tensor = todo.pop()
            for node in step(tensor):
                if node.name in seen:
                    continue
                seen.add(node.name)
                if node.op_type in QUANTIZABLE:
                    found.add(node.name)
                else:
                    todo.extend(node.output if step is forward else node.input)
        return found

    def forward(tensor: str) -> list[onnx.NodeProto]:
        return consumers.get(tensor, [])

    def backward(tensor: str) -> list[onnx.NodeProto]:
        return [producers[tensor]] if tensor in producers else []

    first = walk([i.name for i in graph.input], forward)
    last = walk([o.name for o in graph.output], backward)
    return sorted(first | last)


def pre_process(src: Path, dst: Path) -> None:
    """``quant_pre_process`` without its side effects on the working directory.

    auto_merge: the symbolic shape pass otherwise gives up on the PEW net's Concat of a Resize
    output with an encoder level (same "batch", different symbols). When that pass does give
    up, onnxruntime dumps ``sym_shape_infer_temp.onnx`` plus external data into the current
    directory, hence the chdir; we then fall back to ONNX's own shape inference.
    """
    with contextlib.chdir(dst.parent):
        try:
            quant_pre_process(str(src), str(dst), auto_merge=True)
        except Exception:  # onnxruntime raises a bare Exception here
            quant_pre_process(str(src), str(dst), skip_symbolic_shape=True)


def quantize_model(
    fp32_path: Path,
    out_path: Path,
    calibration: dict[str, np.ndarray],
    cfg: QuantConfig = QuantConfig(),
) -> dict[str, Any]:
    """Write the int8 model of ``fp32_path`` to ``out_path``; returns the quantization record."""
    fp32 = onnx.load(str(fp32_path))
    meta = get_metadata(fp32)
    n_cal = len(next(iter(calibration.values())))
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        pre_process(Path(fp32_path).resolve(), pre)
        pre_model = onnx.load(str(pre))
        exclude = boundary_nodes(pre_model) if cfg.exclude_first_last else []
        onnx.save(pre_model, str(pre))  # boundary_nodes may have named unnamed nodes
        raw = Path(tmp) / "int8.onnx"
        quantize_static(
            str(pre),
            str(raw),
            ArrayReader(calibration, cfg.calibration_batch),
            quant_format=QuantFormat.QDQ if cfg.fmt == "qdq" else QuantFormat.QOperator,
            op_types_to_quantize=list(QUANTIZABLE),
            per_channel=cfg.per_channel,
            activation_type=QuantType.QUInt8 if cfg.activations == "uint8" else QuantType.QInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=exclude,
            calibrate_method={
                "minmax": CalibrationMethod.MinMax,
                "entropy": CalibrationMethod.Entropy,
                "percentile": CalibrationMethod.Percentile,
            }[cfg.method],
        )
        model = onnx.load(str(raw))
    record = {**asdict(cfg), "calibration_samples": n_cal, "excluded_nodes": exclude}
    meta[META_PREFIX + "dtype"] = "int8"
    meta[META_PREFIX + "quantization"] = json.dumps(record, sort_keys=True)
    set_metadata(model, meta)
    check_model(model)
    tmp_out = out_path.with_name(out_path.name + ".tmp")
    onnx.save(model, str(tmp_out))
    tmp_out.replace(out_path)
    return record


def int8_accuracy(
    role: str,
    fp32: LoadedModel,
    int8: LoadedModel,
    inputs: dict[str, np.ndarray],
    labels: np.ndarray | None = None,
) -> dict[str, Any]:
    """How far the int8 model strays from the fp32 one (and from labels, when known)."""
    ref, got = ort_outputs(fp32, inputs), ort_outputs(int8, inputs)
    out: dict[str, Any] = {"n": len(next(iter(inputs.values())))}
    if role == "pew":
        err = abs_error("pew", ref["pew"], got["pew"])
        out["mae_vs_fp32"] = float(err.mean())
        out["mae_vs_fp32_per_value"] = dict(
            zip(
                ("S", "d1", "d2", "th1", "th2"),
                err.mean(axis=(0, 1)).round(6).tolist(),
                strict=True,
            )
        )
        out["max_abs_vs_fp32"] = float(err.max())
        if labels is not None:
            out["mae_vs_labels_fp32"] = float(abs_error("pew", ref["pew"], labels).mean())
            out["mae_vs_labels_int8"] = float(abs_error("pew", got["pew"], labels).mean())
    elif "action" in ref:
        out["action_agreement"] = float((ref["action"] == got["action"]).mean())
        out["max_abs_q"] = float(np.abs(ref["q_values"] - got["q_values"]).max())
    elif "wheel_speeds" in ref:
        out["max_abs_wheel_speed"] = float(np.abs(ref["wheel_speeds"] - got["wheel_speeds"]).max())
    else:
        name = next(iter(ref))
        err = np.abs(ref[name] - got[name])
        out["mae_vs_fp32"] = float(err.mean())
        out["relative_mae"] = float(err.mean() / (np.abs(ref[name]).mean() + 1e-12))
    return out

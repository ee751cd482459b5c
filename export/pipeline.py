"""One checkpoint -> checked ONNX file(s): export, metadata, checks, parity, simplify, int8.

A file only gets its final name once it has passed the ONNX checks and parity; a model that
fails raises :class:`ExportError` and leaves no new file behind.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from torch import nn

from export.metadata import build_metadata, set_metadata
from export.onnx_export import DEFAULT_OPSET, obs_scale, to_onnx
from export.parity import FP32_TOLERANCE, MIN_SAMPLES, ParityReport, check_model, parity
from export.quantize import QuantConfig, int8_accuracy, quantize_model
from export.samples import random_inputs, real_inputs
from export.timing import time_calls
from export.wrappers import deployable
from pew_runtime.contract.models import TensorSpec, file_sha256, load_model
from pew_runtime.contract.spec import Spec


class ExportError(RuntimeError):
    """An export that failed a check; the message says which and by how much."""


@dataclass(frozen=True)
class ExportOptions:
    opset: int = DEFAULT_OPSET
    # Off by default: on the dynamo exporter's graphs onnxslim changes nothing (measured on
    # every role: same node count and ops), so it would only cost a second parity run.
    simplify: bool = False
    data: Path | None = None  # PEW data set root, for real PEW inputs and int8 labels
    samples: int = MIN_SAMPLES  # per parity set (random and real)
    calibration_samples: int = 128
    tolerance: float = FP32_TOLERANCE
    quant: QuantConfig = field(default_factory=QuantConfig)
    latency_runs: int = 100


@dataclass
class Exported:
    """What the manifest and the parity table need to know about one written file."""

    path: Path
    role: str
    variant: str | None
    dtype: str
    source: Path
    checkpoint_sha256: str
    train_steps: int | None
    inputs: list[dict[str, Any]]
    outputs: list[dict[str, Any]]
    parity: dict[str, Any]
    simplified: bool = False
    notes: list[str] = field(default_factory=list)
    int8: dict[str, Any] | None = None  # for an int8 file: its quantization and accuracy

    def manifest_entry(self, directory: Path) -> dict[str, Any]:
        return {
            "file": self.path.relative_to(directory).as_posix(),
            "role": self.role,
            "variant": self.variant,
            "dtype": self.dtype,
            "sha256": file_sha256(self.path),
            "size": self.path.stat().st_size,
            "inputs": self.inputs,
            "outputs": self.outputs,
            "source_checkpoint": self.source.name,
            "checkpoint_sha256": self.checkpoint_sha256,
            "train_steps": self.train_steps,
            "simplified": self.simplified,
            "parity": self.parity,
            **({"int8": self.int8} if self.int8 is not None else {}),
        }


def variant_of(role: str, net: dict[str, Any]) -> str | None:
    """PEW size preset (plus an input ablation); None for the policies."""
    if role not in ("pew", "rgb-features"):
        return None
    variant = str(net.get("variant", "full"))
    ablation = net.get("ablation", "none")
    return variant if ablation in (None, "none") else f"{variant}+{ablation}"


def _slim(model: onnx.ModelProto) -> onnx.ModelProto:
    import onnxslim

    with contextlib.redirect_stdout(io.StringIO()):  # onnxslim prints a summary table
        return onnxslim.slim(model)


def _save(model: onnx.ModelProto, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    onnx.save(model, str(tmp))
    tmp.replace(path)


def export_network(
    module: nn.Module,
    state: dict[str, Any],
    *,
    role: str,
    spec: Spec,
    source: Path,
    out_path: Path,
    options: ExportOptions = ExportOptions(),
) -> Exported:
    """Export ``module`` (a checkpoint's network) as ``role`` to ``out_path``, checked."""
    wrapper = deployable(role, module, spec)
    model, inputs, outputs = to_onnx(wrapper, role, spec, opset=options.opset)
    sha = file_sha256(source)
    variant = variant_of(role, state.get("net", {}))
    meta = build_metadata(
        role=role,
        spec=spec,
        inputs=inputs,
        outputs=outputs,
        checkpoint=state,
        checkpoint_sha256=sha,
        variant=variant,
    )
    n = max(options.samples, 1)
    random = random_inputs(inputs, n, seed=0, obs_scale=obs_scale(wrapper))
    real, _ = real_inputs(role, spec, n, inputs, seed=1, data=options.data)
    source_name = (
        f"PEW data set {options.data} (val split; generated homes if it has < {n})"
        if (options.data and role in ("pew", "rgb-features"))
        else "generated homes (export.samples)"
    )

    # Candidates are checked under a staging name and only renamed once they pass.
    staging = out_path.with_name(out_path.name + ".staging")

    def checked(candidate: onnx.ModelProto) -> ParityReport:
        set_metadata(candidate, meta)
        check_model(candidate)
        _save(candidate, staging)
        return parity(
            wrapper, staging, role, spec, random, real,
            real_source=source_name, tolerance=options.tolerance,
        )  # fmt: skip

    notes: list[str] = []
    report: ParityReport | None = None
    simplified = False
    try:
        if options.simplify:
            try:
                slim = _slim(model)
                notes.append(f"onnxslim: {len(model.graph.node)} -> {len(slim.graph.node)} nodes")
                report = checked(slim)
                simplified = report.ok
                if not report.ok:
                    notes.append(f"onnxslim graph failed parity ({report.max_abs:.2e}); kept plain")
            except Exception as exc:  # onnxslim or the checker; the plain graph is still good
                notes.append(f"onnxslim failed ({type(exc).__name__}: {exc}); kept plain")
        if not simplified:
            report = checked(model)
        assert report is not None
        if not report.ok:
            raise ExportError(
                f"{source.name} -> {out_path.name}: parity failed: max |diff| / (1 + |value|) "
                f"{report.max_rel:.3e} > {options.tolerance:g} (max abs {report.max_abs:.3e}) "
                "or argmax disagrees "
                f"(random {report.random}, real {report.real})"
            )
        staging.replace(out_path)
    finally:
        staging.unlink(missing_ok=True)
    return Exported(
        path=out_path,
        role=role,
        variant=variant,
        dtype="fp32",
        source=source,
        checkpoint_sha256=sha,
        train_steps=state.get("step"),
        inputs=[t.to_dict() for t in inputs],
        outputs=[t.to_dict() for t in outputs],
        parity=report.to_dict(),
        simplified=simplified,
        notes=notes,
    )


def batch_one(inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.ascontiguousarray(v[:1]) for k, v in inputs.items()}


def export_int8(
    fp32: Exported,
    spec: Spec,
    out_path: Path,
    options: ExportOptions = ExportOptions(),
) -> Exported:
    """Quantize a checked fp32 export; records accuracy and p50 latency before/after."""
    role = fp32.role
    inputs_spec = [TensorSpec.from_dict(d) for d in fp32.inputs]
    n_cal = options.calibration_samples
    calib, _ = real_inputs(role, spec, n_cal, inputs_spec, seed=2, data=options.data)
    record = quantize_model(fp32.path, out_path, calib, options.quant)
    ref, q = load_model(fp32.path, role, spec), load_model(out_path, role, spec)
    # Evaluate on samples the calibration did not see.
    evaluate, labels = real_inputs(
        role, spec, options.samples, inputs_spec, seed=3, data=options.data, offset=n_cal
    )
    accuracy = int8_accuracy(role, ref, q, evaluate, labels)
    one = batch_one(evaluate)
    latency = {
        name: time_calls(lambda m=m: m.run(**one), runs=options.latency_runs)["p50_ms"]
        for name, m in (("fp32_p50_ms", ref), ("int8_p50_ms", q))
    }
    latency["speedup"] = latency["fp32_p50_ms"] / latency["int8_p50_ms"]
    return Exported(
        path=out_path,
        role=role,
        variant=fp32.variant,
        dtype="int8",
        source=fp32.source,
        checkpoint_sha256=fp32.checkpoint_sha256,
        train_steps=fp32.train_steps,
        inputs=fp32.inputs,
        outputs=fp32.outputs,
        parity={},
        notes=[],
        int8={"quantization": record, "accuracy": accuracy, "latency": latency},
    )

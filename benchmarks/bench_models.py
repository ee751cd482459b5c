"""Per-model latency for ``pew-nav bench``: onnxruntime beside torch eager, FLOPs, roofline.

* **Which models**: every entry of the directory's ``manifest.json``, plus (unless told not to)
  what a deployment could pick and the directory lacks: a freshly initialised PEW full
  (ResNet18; latency does not depend on training) and the int8 variant of each fp32 PEW model.
  Extras are exported with the real pipeline (parity checked) into a separate directory; the
  model directory is never written to.
* **Timing**: batch-1 calls on one realistic input (``export.samples``), interleaved in rounds
  across all models so that load from other processes hits every model alike; p50/p99/max over all
  rounds (``export.timing.interleaved``, the project's one call timer). onnxruntime sessions are
  opened exactly as the runtime opens them (``pew_runtime.contract.models.session_options``:
  ``threads`` intra-op, 1 inter-op, sequential, no spinning); torch runs under
  ``inference_mode`` with ``torch.set_num_threads(threads)``.
* **torch is optional**: without it (a runtime host) the torch columns are None and the report
  says so; the torch module of a manifest entry is its ``source_checkpoint`` next to the ONNX
  file, when that checkpoint is there. int8 files have no eager counterpart (None).
* **FLOPs** are counted on the ONNX graph at batch 1 (shape inference, then 2 x MACs of every
  Conv / Gemm / MatMul and their quantized forms); ops that cost no multiply-adds (ReLU, pooling,
  the PEW decode) are left out, so this is the dense-compute part. **Peak**: the best of a few
  large fp32 MatMuls through onnxruntime (the same MLAS kernels and thread count as the models);
  ``peak_fraction`` = (FLOPs / p50) / peak. Small models sit far from it (call overhead and
  memory, not arithmetic, bound them): that gap is the point of the figure.
"""

from __future__ import annotations

import contextlib
import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from export.samples import random_inputs, real_inputs
from export.timing import interleaved, ratio
from pew_runtime.contract.models import (
    LoadedModel,
    ModelError,
    TensorSpec,
    file_sha256,
    load_model,
    read_manifest,
    session_options,
)
from pew_runtime.contract.spec import Spec

try:  # the runtime host may lack torch: every torch figure is then None
    import torch
except ImportError:  # pragma: no cover - the dev venv has torch
    torch = None  # type: ignore[assignment]

MAC_OPS = {  # op -> (index of the data input, index of the weight / second input)
    "Conv": (0, 1),
    "ConvInteger": (0, 1),
    "QLinearConv": (0, 3),
    "Gemm": (0, 1),
    "MatMul": (0, 1),
    "MatMulInteger": (0, 1),
    "QLinearMatMul": (0, 3),
}


# ----------------------------------------------------------------------------------------------
# FLOPs from the ONNX graph
# ----------------------------------------------------------------------------------------------


def _dims(value_info: Any) -> list[int | None]:
    shape = value_info.type.tensor_type.shape
    return [d.dim_value if d.HasField("dim_value") else None for d in shape.dim]


def onnx_flops(path: Path) -> dict[str, Any] | None:
    """FLOPs of one batch-1 call (2 x MACs of the MAC ops), per op type; None without onnx."""
    try:
        import onnx
        from onnx import shape_inference
    except ImportError:
        return None
    model = onnx.load(str(path))
    graph = model.graph
    for vi in [*graph.input, *graph.output]:  # the dynamic batch axis -> 1
        for d in vi.type.tensor_type.shape.dim:
            if d.HasField("dim_param"):
                d.dim_value = 1
    del graph.value_info[:]  # stale symbolic shapes; re-infer them at batch 1
    graph = shape_inference.infer_shapes(model, data_prop=True).graph
    shapes: dict[str, list[int | None]] = {i.name: list(i.dims) for i in graph.initializer}
    for vi in [*graph.input, *graph.value_info, *graph.output]:
        shapes.setdefault(vi.name, _dims(vi))
    by_op: dict[str, float] = {}
    unknown = 0
    for node in graph.node:
        if node.op_type not in MAC_OPS:
            continue
        x_i, w_i = MAC_OPS[node.op_type]
        x = shapes.get(node.input[x_i])
        w = shapes.get(node.input[w_i])
        y = shapes.get(node.output[0])
        if not x or not w or not y or None in x or None in w or None in y:
            unknown += 1
            continue
        if node.op_type in ("Conv", "ConvInteger", "QLinearConv"):
            macs = float(np.prod(y)) * float(np.prod(w[1:]))  # W: (Cout, Cin/group, k...)
        elif node.op_type == "Gemm":
            trans_a = any(a.name == "transA" and a.i for a in node.attribute)
            k = x[0] if trans_a else x[-1]
            macs = float(np.prod(y)) * float(k)
        else:  # MatMul: (..., M, K) @ (..., K, N)
            macs = float(np.prod(y)) * float(x[-1])
        by_op[node.op_type] = by_op.get(node.op_type, 0.0) + 2.0 * macs
    return {"flops": sum(by_op.values()), "by_op": by_op, "unsized_nodes": unknown}


# ----------------------------------------------------------------------------------------------
# Machine peak
# ----------------------------------------------------------------------------------------------


def matmul_peak(threads: int, n: int = 1024, repeats: int = 12) -> dict[str, Any]:
    """Best achieved fp32 GFLOP/s of an n x n x n MatMul: onnxruntime (MLAS, ``threads``
    intra-op) when onnx is there to build the graph, else numpy (its BLAS default threads)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    flops = 2.0 * n**3

    def best(fn: Callable[[], object]) -> tuple[float, float]:
        fn()  # warm-up: packing, allocations
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return flops / min(times) / 1e9, flops / float(np.median(times)) / 1e9

    out: dict[str, Any] = {"n": n, "repeats": repeats, "threads": threads}
    numpy_best, numpy_median = best(lambda: a @ b)
    out["numpy_gflops"] = numpy_best
    out["numpy_median_gflops"] = numpy_median
    try:
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        out.update(source="numpy (BLAS default threads)", peak_gflops=numpy_best)
        return out
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["y"])],
        "peak",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])],
        [numpy_helper.from_array(b, "b")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)
    sess = ort.InferenceSession(
        model.SerializeToString(), session_options(threads), providers=["CPUExecutionProvider"]
    )
    ort_best, ort_median = best(lambda: sess.run(None, {"a": a}))
    out.update(
        source=f"onnxruntime MatMul fp32, intra_op={threads}",
        peak_gflops=ort_best,
        ort_median_gflops=ort_median,
    )
    return out


# ----------------------------------------------------------------------------------------------
# The model set
# ----------------------------------------------------------------------------------------------


@dataclass
class BenchModel:
    name: str
    role: str
    dtype: str
    variant: str | None
    path: Path
    origin: str  # "manifest" or "extra (fresh ...)"
    checkpoint: Path | None = None  # torch source, when there is one
    torch_module: Any = None  # built lazily
    notes: list[str] = field(default_factory=list)


def manifest_models(directory: Path) -> list[BenchModel]:
    out = []
    for e in read_manifest(directory)["models"]:
        path = Path(directory) / e["file"]
        ckpt = e.get("source_checkpoint")
        ckpt_path = Path(directory) / ckpt if ckpt else None
        dtype = str(e.get("dtype") or "fp32")
        out.append(
            BenchModel(
                name=Path(e["file"]).stem,
                role=e["role"],
                dtype=dtype,
                variant=e.get("variant"),
                path=path,
                origin="manifest",
                checkpoint=ckpt_path if ckpt_path and ckpt_path.is_file() else None,
            )
        )
    return out


def add_extras(
    models: list[BenchModel],
    spec: Spec,
    out_dir: Path,
    *,
    pew_full: bool = True,
    int8: bool = True,
    say: Callable[[str], None] = print,
) -> list[BenchModel]:
    """Export what the set lacks (needs torch for the fresh PEW full, onnx for int8)."""
    extras: list[BenchModel] = []
    out_dir.mkdir(parents=True, exist_ok=True)
    have_full = any(m.role == "pew" and m.variant == "full" for m in models)
    if pew_full and not have_full:
        if torch is None:
            say("bench: no torch: PEW full (ResNet18) not exported")
        else:
            extras.append(_fresh_pew_full(spec, out_dir, say))
    if int8:
        fp32_pews = [m for m in [*models, *extras] if m.role == "pew" and m.dtype == "fp32"]
        for m in fp32_pews:
            if any(o.role == "pew" and o.dtype == "int8" and o.variant == m.variant
                   for o in models):  # fmt: skip
                continue
            extras.append(_int8_of(m, spec, out_dir, say))
    return extras


def _fresh_pew_full(spec: Spec, out_dir: Path, say: Callable[[str], None]) -> BenchModel:
    from export.pipeline import ExportOptions, export_network
    from training.nets.checkpoint import load_checkpoint, save_fresh_checkpoint
    from training.nets.pew import PewNetConfig

    path = out_dir / "pew_full_fresh.onnx"
    ckpt = out_dir / "pew_full_fresh.pt"
    if not (path.is_file() and ckpt.is_file() and _loads(path, "pew", spec)):
        say("bench: exporting a freshly initialised PEW full (ResNet18) ...")
        save_fresh_checkpoint(ckpt, "pew", spec, PewNetConfig.preset("full").to_dict())
        module, ckpt_spec, state = load_checkpoint(ckpt)
        with contextlib.redirect_stdout(io.StringIO()):
            export_network(module, state, role="pew", spec=ckpt_spec, source=ckpt,
                           out_path=path, options=ExportOptions(samples=8))  # fmt: skip
    return BenchModel("pew_full_fresh", "pew", "fp32", "full", path, "extra (fresh init)", ckpt)


def _int8_of(m: BenchModel, spec: Spec, out_dir: Path, say: Callable[[str], None]) -> BenchModel:
    from export.quantize import quantize_model

    # Named after the source's content, so a re-trained source gets a new int8 file.
    path = out_dir / f"{m.name}.int8.{file_sha256(m.path)[:10]}.onnx"
    if not (path.is_file() and _loads(path, "pew", spec)):
        say(f"bench: quantizing {m.name} to int8 ...")
        fp32 = load_model(m.path, "pew", spec)
        calib, _ = real_inputs("pew", spec, 32, list(fp32.info.inputs), seed=2)
        quantize_model(m.path, path, calib)
    return BenchModel(f"{m.name}.int8", "pew", "int8", m.variant, path, f"extra (int8 of {m.name})")


def _loads(path: Path, role: str, spec: Spec) -> bool:
    try:
        load_model(path, role, spec)
        return True
    except ModelError:
        return False


# ----------------------------------------------------------------------------------------------
# Timing
# ----------------------------------------------------------------------------------------------


def _inputs(loaded: LoadedModel, spec: Spec) -> dict[str, np.ndarray]:
    specs: list[TensorSpec] = list(loaded.info.inputs)
    try:
        one, _ = real_inputs(loaded.role, spec, 1, specs, seed=9)
    except Exception:  # an odd role without a realistic generator: shapes are what matter
        one = random_inputs(specs, 1, seed=9)
    return {k: np.ascontiguousarray(v) for k, v in one.items()}


def _torch_fn(m: BenchModel, inputs: dict[str, np.ndarray], spec: Spec) -> Callable | None:
    if torch is None or m.dtype != "fp32":
        return None
    if m.torch_module is None:
        if m.checkpoint is None:
            m.notes.append("no torch checkpoint beside the ONNX file")
            return None
        from export.wrappers import deployable
        from training.nets.checkpoint import load_checkpoint

        module, ckpt_spec, _ = load_checkpoint(m.checkpoint)
        m.torch_module = deployable(m.role, module, ckpt_spec)
    wrapper = m.torch_module
    tensors = [torch.from_numpy(v.copy()) for v in inputs.values()]

    def eager() -> object:
        with torch.inference_mode():
            return wrapper(*tensors)

    return eager


def time_models(
    models: list[BenchModel],
    spec: Spec,
    *,
    threads: int = 1,
    rounds: int = 5,
    budget_s: float = 2.0,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Interleaved batch-1 timing of every model on onnxruntime and (fp32) torch eager."""
    if torch is not None:
        torch.set_num_threads(threads)
    fns: dict[tuple[int, str], Callable[[], object]] = {}  # (model index, engine) -> call
    for i, m in enumerate(models):
        loaded = load_model(m.path, m.role, spec, threads=threads)
        one = _inputs(loaded, spec)
        fns[(i, "ort")] = lambda lm=loaded, x=one: lm.run(**x)
        eager = _torch_fn(m, one, spec)
        if eager is not None:
            fns[(i, "torch")] = eager
    samples = interleaved(fns, rounds=rounds, budget_s=budget_s, warmup=3, min_calls=5,
                          max_calls=2000, progress=progress)  # fmt: skip
    rows = []
    for i, m in enumerate(models):
        mine = {engine: v * 1e6 for (j, engine), v in samples.items() if j == i}
        ort_us = mine["ort"]
        torch_us = mine.get("torch")
        flops = onnx_flops(m.path)
        row: dict[str, Any] = {
            "name": m.name,
            "role": m.role,
            "dtype": m.dtype,
            "variant": m.variant,
            "file": str(m.path),
            "origin": m.origin,
            "ort_p50_us": float(np.percentile(ort_us, 50)),
            "ort_p99_us": float(np.percentile(ort_us, 99)),
            "ort_max_us": float(ort_us.max()),
            "ort_calls": len(ort_us),
            "ort_throughput_per_s": float(1e6 / ort_us.mean()),
            "torch_p50_us": None if torch_us is None else float(np.percentile(torch_us, 50)),
            "torch_p99_us": None if torch_us is None else float(np.percentile(torch_us, 99)),
            "torch_max_us": None if torch_us is None else float(torch_us.max()),
            "torch_over_ort": None if torch_us is None else ratio(torch_us, ort_us),
            "gflops": None if flops is None else flops["flops"] / 1e9,
            "flops_by_op": None if flops is None else flops["by_op"],
            "notes": [*m.notes, *(["int8: no eager torch counterpart"] * (m.dtype == "int8"))],
            "samples_us": ort_us.tolist()[:: max(1, len(ort_us) // 400)],  # thinned, for plots
        }
        rows.append(row)
    return rows


def add_peak_fraction(rows: list[dict[str, Any]], peak_gflops: float) -> None:
    """Achieved GFLOP/s at p50 over the fp32 peak. An int8 model's multiply-adds are int8
    (VNNI does several per fp32 slot), so its fraction of the fp32 peak can exceed 1."""
    for r in rows:
        g = r.get("gflops")
        r["achieved_gflops"] = None if g is None else g / (r["ort_p50_us"] * 1e-6)
        r["peak_fraction"] = None if g is None else r["achieved_gflops"] / peak_gflops
        r["peak_basis"] = "fp32 matmul peak" + (
            " (int8 ops: may exceed 1)" * (r["dtype"] == "int8")
        )


def thread_settings(threads: int) -> dict[str, Any]:
    return {
        "ort_intra_op_threads": threads,
        "ort_inter_op_threads": 1,
        "ort_execution_mode": "sequential",
        "ort_spinning": False,
        "torch_threads": None if torch is None else torch.get_num_threads(),
        "torch_available": torch is not None,
    }


def torch_version() -> str | None:
    return None if torch is None else str(torch.__version__)

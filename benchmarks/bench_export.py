"""Latency of the exported models: onnxruntime beside torch eager, fp32 beside int8.

    .venv/bin/python benchmarks/bench_export.py [--threads 1 2] [--rounds 5] [--quant-variants]

Builds freshly initialised networks at the paper's sizes (PEW full and lite, HL 512/256,
LL 512; latency does not depend on training), exports them with the real pipeline (checks and
parity included), quantizes the PEW models (and the MLPs, to show whether int8 helps there), and
times batch-1 calls on one realistic input. Calls are interleaved in rounds across all models
(``export.timing.interleaved``) so that load from other processes on the machine hits every
model alike; p50/p99 are over all rounds. torch runs under ``inference_mode`` with
``torch.set_num_threads`` equal to the ORT intra-op thread count.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from export.pipeline import ExportOptions, export_network
from export.quantize import QuantConfig, int8_accuracy, quantize_model
from export.samples import real_inputs
from export.timing import interleaved
from export.wrappers import deployable
from pew_runtime.contract.models import load_model
from pew_runtime.contract.spec import DEFAULT_SPEC
from training.nets.checkpoint import load_checkpoint, save_fresh_checkpoint
from training.nets.pew import PewNetConfig

MODELS = {
    "pew-full": ("pew", PewNetConfig.preset("full").to_dict()),
    "pew-lite": ("pew", PewNetConfig.preset("lite").to_dict()),
    "hl": ("hl", {"hidden": [512, 256]}),
    "ll": ("ll", {"hidden": 512}),
}
QUANT_VARIANTS = {
    "int8": QuantConfig(),  # QDQ, per-channel, u8 activations / s8 weights
    "int8-pertensor": QuantConfig(per_channel=False),
    "int8-qop": QuantConfig(fmt="qoperator"),
    "int8-s8s8": QuantConfig(activations="int8"),
    "int8-keep-ends": QuantConfig(exclude_first_last=True),
}


def build(out: Path, key: str) -> tuple[Path, object, object]:
    role, net = MODELS[key]
    ckpt = save_fresh_checkpoint(out / f"{key}.pt", role, DEFAULT_SPEC, net)
    module, spec, state = load_checkpoint(ckpt)
    exported = export_network(
        module, state, role=role, spec=spec, source=ckpt, out_path=out / f"{key}.onnx",
        options=ExportOptions(),
    )  # fmt: skip
    print(f"exported {key}: parity max |d| {exported.parity['max_abs']:.2e}", flush=True)
    return exported.path, deployable(role, module, spec), exported


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--budget", type=float, default=3.0, help="seconds per model per setting")
    ap.add_argument("--quant-variants", action="store_true", help="also try other int8 schemes")
    ap.add_argument("--out", type=Path, help="keep the models here (default: a temp dir)")
    args = ap.parse_args(argv)

    tmp = tempfile.TemporaryDirectory()
    out = args.out or Path(tmp.name)
    out.mkdir(parents=True, exist_ok=True)
    print(f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} cores visible")
    print(f"torch {torch.__version__}, onnxruntime {ort.__version__}")
    variants = QUANT_VARIANTS if args.quant_variants else {"int8": QUANT_VARIANTS["int8"]}

    files: dict[str, tuple[str, Path, object | None]] = {}
    accuracy: dict[str, dict] = {}
    for key in MODELS:
        role = MODELS[key][0]
        path, wrapper, _ = build(out, key)
        files[key] = (role, path, wrapper)
        inputs_spec = load_model(path, role, DEFAULT_SPEC).info.inputs
        calib, _ = real_inputs(role, DEFAULT_SPEC, 128, list(inputs_spec), seed=2)
        evaluate, labels = real_inputs(role, DEFAULT_SPEC, 256, list(inputs_spec), seed=3)
        for vname, cfg in variants.items():
            if role != "pew" and vname != "int8":
                continue
            qpath = out / f"{key}.{vname}.onnx"
            quantize_model(path, qpath, calib, cfg)
            files[f"{key} {vname}"] = (role, qpath, None)
            ref, q = load_model(path, role, DEFAULT_SPEC), load_model(qpath, role, DEFAULT_SPEC)
            accuracy[f"{key} {vname}"] = int8_accuracy(role, ref, q, evaluate, labels)

    for threads in args.threads:
        torch.set_num_threads(threads)
        print(f"\n== threads: ORT intra_op={threads} inter_op=1 sequential; torch {threads} ==")
        cands: dict[str, Callable[[], object]] = {}
        for name, (role, path, wrapper) in files.items():
            model = load_model(path, role, DEFAULT_SPEC, threads=threads, spin=threads > 1)
            one_np, _ = real_inputs(role, DEFAULT_SPEC, 1, list(model.info.inputs), seed=9)
            cands[f"{name} ort"] = lambda m=model, x=one_np: m.run(**x)
            if wrapper is not None:
                one_t = [torch.from_numpy(np.ascontiguousarray(v)) for v in one_np.values()]

                def eager(w: object = wrapper, x: list = one_t) -> object:
                    with torch.inference_mode():
                        return w(*x)  # type: ignore[operator]

                cands[f"{name} torch"] = eager
        # Each round gives every candidate ~budget / rounds of calls, in turn.
        samples = interleaved(cands, rounds=args.rounds, budget_s=args.budget, warmup=5,
                              min_calls=10, max_calls=400)  # fmt: skip
        stats = {
            name: (float(np.percentile(ms, 50)), float(np.percentile(ms, 99)))
            for name, ms in ((n, v * 1e3) for n, v in samples.items())
        }
        print(f"{'model':28s} {'ORT p50':>9s} {'ORT p99':>9s} {'torch p50':>10s} {'torch p99':>10s}"
              f" {'torch/ORT':>9s} {'vs fp32':>8s}")  # fmt: skip
        for name in files:
            o50, o99 = stats[f"{name} ort"]
            t = stats.get(f"{name} torch")
            base = name.split(" ")[0]
            speedup = stats[f"{base} ort"][0] / o50 if " " in name else None
            print(
                f"{name:28s} {o50:9.3f} {o99:9.3f} "
                + (f"{t[0]:10.3f} {t[1]:10.3f} {t[0] / o50:8.2f}x" if t else f"{'-':>10s} "
                   f"{'-':>10s} {'-':>9s}")
                + (f" {speedup:7.2f}x" if speedup else "")
            )  # fmt: skip
    print("\nint8 accuracy vs the fp32 model (256 synthetic-room inputs, untrained weights)")
    for name, acc in accuracy.items():
        shown = {k: v for k, v in acc.items() if k != "mae_vs_fp32_per_value"}
        print(f"  {name:22s} {shown}")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

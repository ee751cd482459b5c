"""Do onnxruntime session settings or IOBinding make the LL network's batch-1 call faster?

    taskset -c 1 .venv/bin/python benchmarks/bench_ort_options.py            # models/ll.onnx
    taskset -c 1 .venv/bin/python benchmarks/bench_ort_options.py --rounds 400

Each variant is the runtime's session (``models.session_options(1)``) with one change: memory arena
off, memory pattern off, basic graph optimisation, no weight pre-packing, denormals as zero; plus
the runtime's session called through ``run_with_iobinding`` with input and output bound once to
numpy buffers. Every variant is checked to give the default's outputs, then timed round-robin (so
load hits them alike), back to back and 0.5 ms after a warm-up call. Prints p50 / p90 in
microseconds; nothing here is a pass/fail check (docs/results.md, "Tried and not kept").
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pew_runtime.contract.models import session_options  # noqa: E402

CPU = ["CPUExecutionProvider"]


def _session(model: Path, change: Callable[[ort.SessionOptions], None] | None) -> Any:
    opts = session_options(1)
    if change is not None:
        change(opts)
    return ort.InferenceSession(str(model), opts, providers=CPU)


def variants(model: Path, x: np.ndarray) -> dict[str, Callable[[], object]]:
    def entry(key: str) -> Callable[[ort.SessionOptions], None]:
        return lambda o: o.add_session_config_entry(key, "1")

    changes: dict[str, Callable[[ort.SessionOptions], None] | None] = {
        "default": None,
        "no arena": lambda o: setattr(o, "enable_cpu_mem_arena", False),
        "no mem pattern": lambda o: setattr(o, "enable_mem_pattern", False),
        "basic graph opt": lambda o: setattr(
            o, "graph_optimization_level", ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        ),
        "no pre-packing": entry("session.disable_prepacking"),
        "denormals as 0": entry("session.set_denormal_as_zero"),
    }
    name = "obs"
    calls: dict[str, Callable[[], object]] = {}
    for label, change in changes.items():
        s = _session(model, change)
        name = s.get_inputs()[0].name
        calls[label] = lambda s=s, name=name: s.run(None, {name: x})
    s = _session(model, None)
    binding = s.io_binding()
    bound_in = x.copy()
    binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(bound_in))
    outputs = []
    for o in s.get_outputs():
        out = np.zeros([1 if not isinstance(d, int) else d for d in o.shape], np.float32)
        binding.bind_ortvalue_output(o.name, ort.OrtValue.ortvalue_from_numpy(out))
        outputs.append(out)

    def bound() -> list[np.ndarray]:
        s.run_with_iobinding(binding)
        return outputs

    calls["iobinding"] = bound
    want = calls["default"]()
    for label, fn in calls.items():  # a faster wrong answer is no answer
        got = fn()
        if not all(np.allclose(g, w, atol=1e-6) for g, w in zip(got, want, strict=True)):
            raise SystemExit(f"{label}: outputs differ from the default session's")
    return calls


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=REPO / "models" / "ll.onnx")
    p.add_argument("--rounds", type=int, default=200)
    args = p.parse_args(argv)
    if not args.model.is_file():
        p.error(f"--model {args.model}: no such file")
    if args.rounds < 1:
        p.error("--rounds must be >= 1")
    probe = ort.InferenceSession(str(args.model), session_options(1), providers=CPU)
    dim = probe.get_inputs()[0].shape[-1]
    x = np.random.default_rng(0).uniform(0, 1, (1, dim)).astype(np.float32)
    calls = variants(args.model, x)
    hot: dict[str, list[float]] = {k: [] for k in calls}
    warm: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(args.rounds):
        for label, fn in calls.items():
            fn()
            t = time.perf_counter()
            fn()
            hot[label].append((time.perf_counter() - t) * 1e6)
            time.sleep(0.0005)
            t = time.perf_counter()
            fn()
            warm[label].append((time.perf_counter() - t) * 1e6)

    def q(v: list[float]) -> str:
        return f"{np.percentile(v, 50):6.1f} / {np.percentile(v, 90):6.1f}"

    print(f"{args.model.name}, batch 1, us p50 / p90 over {args.rounds} rounds:")
    print(f"{'variant':16s} {'back to back':>16s} {'0.5 ms after':>16s}")
    for label in calls:
        print(f"{label:16s} {q(hot[label]):>16s} {q(warm[label]):>16s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

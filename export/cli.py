"""``pew-nav export``: every checkpoint in a directory -> checked ONNX files plus a manifest.

    pew-nav export --checkpoints runs/ --out models/ [--int8] [--opset N] [--data DIR]
                   [--simplify/--no-simplify] [--rgb-features auto|always|never]

Each ``*.pt`` becomes ``<stem>.onnx`` (and ``<stem>.int8.onnx`` with ``--int8``, for the PEW
models); a PEW checkpoint also gives ``<stem>.rgb-features.onnx`` when the directory holds an
hl-lidar-rgb checkpoint to use it (``auto``). Prints a parity table (and the int8 report),
writes ``<out>/manifest.json``, and exits non-zero if any checkpoint failed.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from export.onnx_export import DEFAULT_OPSET, MIN_OPSET
from export.parity import MIN_SAMPLES
from pew_runtime.cli.args import Parser, UsageError, guard
from pew_runtime.contract.roles import INT8_ROLES

PROG = "pew-nav export"


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Export checkpoints to ONNX with the runtime's contract.")
    p.add_argument("--checkpoints", type=Path, required=True, help="directory of *.pt files")
    p.add_argument("--out", type=Path, default=Path("models"), help="output directory")
    p.add_argument("--int8", action="store_true", help="also write int8 PEW models")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (>= {MIN_OPSET})")
    p.add_argument("--data", type=Path, help="PEW data set: real PEW inputs and int8 labels")
    p.add_argument(
        "--simplify",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="run onnxslim (parity re-checked; kept only if it passes)",
    )
    p.add_argument(
        "--rgb-features",
        choices=("auto", "always", "never"),
        default="auto",
        help="export PEW checkpoints' ResNet features (auto: if an hl-lidar-rgb is present)",
    )
    p.add_argument("--samples", type=int, default=MIN_SAMPLES, help="inputs per parity set")
    return p


@dataclass
class Job:
    checkpoint: Path
    role: str
    out: Path


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _fmt(value: Any, spec: str = ".2e") -> str:
    return "-" if value is None else format(value, spec)


def _parity_table(rows: list[Any]) -> str:
    head = ("file", "role", "variant", "random max|d|", "real max|d|", "argmax ties", "ok")
    lines = [head]
    for e in rows:
        p = e.parity
        ties = p["random"]["action_near_ties"] + p["real"]["action_near_ties"]
        lines.append(
            (
                e.path.name,
                e.role,
                e.variant or "-",
                _fmt(p["random"]["max_abs"]),
                _fmt(p["real"]["max_abs"]),
                str(ties) if "action" in {o["name"] for o in e.outputs} else "-",
                "yes" if p["ok"] else "NO",
            )
        )
    return _table(lines)


def _int8_table(rows: list[Any]) -> str:
    head = ("file", "fp32 p50 ms", "int8 p50 ms", "speedup", "MAE vs fp32", "MAE vs labels f/i")
    lines = [head]
    for e in rows:
        acc, lat = e.int8["accuracy"], e.int8["latency"]
        labels = (
            f"{acc['mae_vs_labels_fp32']:.4f}/{acc['mae_vs_labels_int8']:.4f}"
            if "mae_vs_labels_int8" in acc
            else "-"
        )
        lines.append(
            (
                e.path.name,
                f"{lat['fp32_p50_ms']:.2f}",
                f"{lat['int8_p50_ms']:.2f}",
                f"{lat['speedup']:.2f}x",
                _fmt(acc.get("mae_vs_fp32"), ".4f"),
                labels,
            )
        )
    return _table(lines)


def _table(lines: list[tuple[str, ...]]) -> str:
    widths = [max(len(row[k]) for row in lines) for k in range(len(lines[0]))]
    rows = ("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in lines)
    return "\n".join(row.rstrip() for row in rows)


def _plan(args: argparse.Namespace) -> tuple[list[Job], dict[Path, Any], list[str]]:
    """Load every checkpoint (so a corrupt one is reported before any long export)."""
    from training.nets.checkpoint import load_checkpoint

    ckpt_dir: Path = args.checkpoints
    if not ckpt_dir.is_dir():
        raise UsageError(f"no checkpoint directory at {ckpt_dir}")
    paths = sorted(ckpt_dir.glob("*.pt"))
    if not paths:
        raise UsageError(f"no *.pt checkpoints in {ckpt_dir}")
    loaded: dict[Path, Any] = {}
    errors: list[str] = []
    for path in paths:
        try:
            loaded[path] = load_checkpoint(path)
        except Exception as exc:  # torch, spec and state-dict errors all mean "unusable"
            errors.append(f"{path.name}: not a usable pew-nav checkpoint: {_first_line(exc)}")
    roles = {state["role"] for _, _, state in loaded.values()}
    want_features = args.rgb_features == "always" or (
        args.rgb_features == "auto" and "hl-lidar-rgb" in roles
    )
    jobs = []
    for path, (_, _, state) in loaded.items():
        jobs.append(Job(path, state["role"], args.out / f"{path.stem}.onnx"))
        if state["role"] == "pew" and want_features:
            jobs.append(Job(path, "rgb-features", args.out / f"{path.stem}.rgb-features.onnx"))
    return jobs, loaded, errors


def run(args: argparse.Namespace) -> int:
    from export.manifest import write_manifest
    from export.pipeline import ExportOptions, export_int8, export_network

    if args.opset < MIN_OPSET:
        raise UsageError(f"--opset must be >= {MIN_OPSET}, got {args.opset}")
    if args.samples < MIN_SAMPLES:
        raise UsageError(f"--samples must be >= {MIN_SAMPLES}, got {args.samples}")
    if args.data is not None and not (args.data / "manifest.json").is_file():
        raise UsageError(f"no PEW data set at {args.data} (missing manifest.json)")
    jobs, loaded, errors = _plan(args)
    args.out.mkdir(parents=True, exist_ok=True)
    options = ExportOptions(
        opset=args.opset, simplify=args.simplify, data=args.data, samples=args.samples
    )
    done, quantized = [], []
    for job in jobs:
        module, spec, state = loaded[job.checkpoint]
        print(f"exporting {job.checkpoint.name} as {job.role} -> {job.out}", flush=True)
        try:
            exported = export_network(
                module, state, role=job.role, spec=spec, source=job.checkpoint,
                out_path=job.out, options=options,
            )  # fmt: skip
            done.append(exported)
            for note in exported.notes:
                print(f"  note: {note}")
            if args.int8 and job.role in INT8_ROLES:
                int8_path = job.out.with_name(job.out.stem + ".int8.onnx")
                print(f"quantizing {job.out.name} -> {int8_path.name}", flush=True)
                quantized.append(export_int8(exported, spec, int8_path, options))
        except Exception as exc:
            errors.append(f"{job.checkpoint.name} ({job.role}): {_first_line(exc)}")
    _check_feature_widths(loaded, done)
    if done:
        print("\nparity (onnxruntime vs torch, fp32)\n" + _parity_table(done))
    if quantized:
        print("\nint8 (ORT p50 at batch 1, 1 thread)\n" + _int8_table(quantized))
    if done or quantized:
        path, notes = write_manifest(args.out, [*done, *quantized])
        for note in notes:
            print(f"note: {note}")
        print(f"\nwrote {path} ({len(done) + len(quantized)} models from this run)")
    for line in errors:
        print(f"{PROG}: error: {line}", file=sys.stderr)
    return 1 if errors else 0


def _check_feature_widths(loaded: dict[Path, Any], done: list[Any]) -> None:
    """An hl-lidar-rgb policy is only usable with a feature model of its input width."""
    widths = {o["shape"][1] for e in done if e.role == "rgb-features" for o in e.outputs}
    for path, (_, _, state) in loaded.items():
        if state["role"] == "hl-lidar-rgb":
            need = state["net"].get("rgb_features")
            if need not in widths:
                print(
                    f"{PROG}: warning: {path.name} takes {need} RGB features, but no exported "
                    f"rgb-features model has that width (have {sorted(widths) or 'none'})",
                    file=sys.stderr,
                )


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())

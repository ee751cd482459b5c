"""``pew-nav bench``: latency of the models and of the deployed runtime, on this machine.

    pew-nav bench --models models/ [--duration S] [--json FILE] [--md FILE] [--png FILE]
                  [--against synthetic|sim] [--quick] [--only models|e2e] [--threads N]

Three phases, all in one run so their figures are comparable (docs/bench.md says what each
measures and how to read it):

1. **machine**: CPU, cores, load average, versions, and the fp32 matmul peak
   (``benchmarks.bench_models.matmul_peak``) on the models' thread count;
2. **models**: onnxruntime p50/p99/max at batch 1 and throughput beside torch eager, FLOPs and
   the fraction of the peak, for the model set plus a fresh PEW full and int8 variants
   (``benchmarks.bench_models``);
3. **end to end**: ``pew-nav run`` as its own process against a synthetic sensor publisher or
   the sim bridge, over loopback zenoh (``benchmarks.bench_e2e``): scan -> cmd_wheels, the
   zenoh round trip of the same payloads, loop timing, CPU and peak RSS.

It lives in the ``benchmarks`` package, above every other: it needs torch (optional here) and
the exporter for the extra models, and may start the sim bridge; the e2e machinery it drives
is torch-free. ``pew-nav bench`` runs it (``pew_runtime.cli.dispatch``).
Exit status: 0 on success, 1 when the models or a phase fail, 2 for a bad command line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmarks.bench_e2e import E2EOptions, measure_e2e
from benchmarks.machine import machine_info
from pew_runtime.cli.args import Parser, UsageError, guard
from pew_runtime.contract.models import ModelError, read_manifest
from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import ConfigError, load_config
from pew_runtime.wire.transport import free_loopback_port

PROG = "pew-nav bench"
TARGETS = {"runtime_overhead_p50_us": 300.0, "ll_jitter_p99_us": 2000.0}


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Latency benchmark: models, runtime end to end, loops.")
    p.add_argument("--models", type=Path, required=True, help="model directory (manifest.json)")
    p.add_argument("--duration", type=float, help="measured e2e seconds (default 30; quick 5)")
    p.add_argument("--warmup", type=float, help="seconds before measuring (default 3; quick 2)")
    p.add_argument("--json", type=Path, help="write the full result as JSON")
    p.add_argument("--md", type=Path, help="write a markdown report")
    p.add_argument("--png", type=Path, help="write latency histograms")
    p.add_argument("--against", choices=("synthetic", "sim"), default="synthetic",
                   help="sensor side: synthetic publisher (default) or the sim bridge")  # fmt: skip
    p.add_argument("--world", default="test-a", help="world for --against sim (default test-a)")
    p.add_argument("--quick", action="store_true",
                   help="short run: 5 s e2e, small timing budget, no PEW full export")  # fmt: skip
    p.add_argument("--only", choices=("models", "e2e"), help="run one phase only")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    p.add_argument("--budget", type=float, help="timing seconds per model and engine")
    p.add_argument("--no-extras", action="store_true", help="only the manifest's models")
    p.add_argument("--extras-dir", type=Path,
                   help="keep (and reuse) the extra exported models here")  # fmt: skip
    p.add_argument("--label", default="", help="a note stored with the result")
    p.add_argument("--runtime-config", type=Path, metavar="TOML",
                   help="the runtime's config for the e2e run (A/B of loops settings)")  # fmt: skip
    p.add_argument("--trace", action="store_true",
                   help="the runtime times each stage of its scan-driven LL ticks: the report "
                   "says where its share of scan -> cmd_wheels goes")  # fmt: skip
    p.add_argument("--runtime-src", type=Path, help=argparse.SUPPRESS)  # before/after runs
    return p


def _check(args: argparse.Namespace) -> None:
    if not args.models.is_dir():
        raise UsageError(f"--models {args.models}: no such directory")
    for name in ("duration", "warmup", "budget"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise UsageError(f"--{name} must be > 0, got {value}")
    if args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    if args.runtime_src is not None and not (args.runtime_src / "pew_runtime").is_dir():
        raise UsageError(f"--runtime-src {args.runtime_src}: no pew_runtime package there")
    if args.runtime_config is not None:
        try:
            load_config(args.runtime_config)
        except ConfigError as exc:
            raise UsageError(f"--runtime-config: {exc}") from exc


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _bar(total: float, desc: str, unit: str) -> Any:
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False)


# ----------------------------------------------------------------------------------------------
# Phases
# ----------------------------------------------------------------------------------------------


def models_phase(args: argparse.Namespace, extras_dir: Path) -> tuple[list, dict, dict]:
    from benchmarks import bench_models as bm

    _say(f"{PROG}: measuring the fp32 matmul peak ...")
    peak = bm.matmul_peak(args.threads, n=512 if args.quick else 1024,
                          repeats=6 if args.quick else 12)  # fmt: skip
    models = bm.manifest_models(args.models)
    if not args.no_extras:
        models += bm.add_extras(models, DEFAULT_SPEC, extras_dir, pew_full=not args.quick,
                                int8=True, say=_say)  # fmt: skip
    budget = args.budget or (0.3 if args.quick else 2.0)
    rounds = 3 if args.quick else 5
    bar = _bar(rounds * 2 * len(models), "models", "batch")
    last = [0]

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - last[0])
            last[0] = done

    rows = bm.time_models(models, DEFAULT_SPEC, threads=args.threads, rounds=rounds,
                          budget_s=budget, progress=progress)  # fmt: skip
    if bar is not None:
        bar.close()
    bm.add_peak_fraction(rows, peak["peak_gflops"])
    return rows, peak, bm.thread_settings(args.threads)


def _sim_hooks(world: str) -> tuple[Any, Any]:
    """The sim bridge as the sensor side (imported here: only ``--against sim`` needs it)."""
    from sim_bridge.bridge.protocol import ResetRequest, reset_episode

    def bridge(port: int) -> list[str]:
        return [sys.executable, "-m", "pew_runtime.cli.dispatch", "sim", "--world", world,
                "--port", str(port), "--time-limit", "3600"]  # fmt: skip

    def start(session: Any) -> None:
        reset_episode(session, ResetRequest(band=(5.0, 8.0), seed=0, time_limit_s=3600.0))

    return bridge, start


def e2e_phase(args: argparse.Namespace) -> dict[str, Any]:
    duration = args.duration or (5.0 if args.quick else 30.0)
    warmup = args.warmup or (2.0 if args.quick else 3.0)
    options = E2EOptions(duration_s=duration, warmup_s=warmup, against=args.against,
                         runtime_src=args.runtime_src,
                         runtime_config=args.runtime_config, trace=args.trace)  # fmt: skip
    bridge = start = None
    if args.against == "sim":
        bridge, start = _sim_hooks(args.world)
    _say(f"{PROG}: end to end against {args.against}, {duration:g} s after {warmup:g} s warm-up")
    bar = _bar(duration, "e2e", "s")
    last = [0.0]

    def progress(done: float, total: float) -> None:
        if bar is not None:
            bar.update(done - last[0])
            last[0] = done

    try:
        return measure_e2e(args.models, options, port=free_loopback_port(), spec=DEFAULT_SPEC,
                           sensor_process=bridge, start_episode=start,
                           progress=progress)  # fmt: skip
    finally:
        if bar is not None:
            bar.close()


# ----------------------------------------------------------------------------------------------
# Reports
# ----------------------------------------------------------------------------------------------


def _f(value: Any, spec: str = ".0f", scale: float = 1.0) -> str:
    if value is None:
        return "-"
    return format(value * scale, spec)


def markdown(result: dict[str, Any]) -> str:
    m = result["machine"]
    load = ", ".join(f"{v:.2f}" for v in m["load_average"])
    lines = [
        f"# pew-nav bench ({result['created']})",
        "",
        f"Machine: {m['cpu_model']}, {m['cores']} cores; load average at start {load}, "
        f"at end {', '.join(f'{v:.2f}' for v in result['load_average_end'])}. "
        f"Versions: python {m['python']}, "
        + ", ".join(f"{k} {v}" for k, v in m["versions"].items())
        + ".",
        "",
    ]
    if result.get("label"):
        lines += [f"Label: {result['label']}", ""]
    if result.get("models"):
        peak, th = result["peak"], result["threads"]
        torch_note = "" if th["torch_available"] else " No torch here: torch columns empty."
        lines += [
            "## Models (batch 1)",
            "",
            f"Threads: onnxruntime intra-op {th['ort_intra_op_threads']}, inter-op 1, "
            f"sequential, no spinning; torch {th['torch_threads']}.{torch_note} "
            f"Peak: {peak['peak_gflops']:.1f} GFLOP/s ({peak['source']}, {peak['n']}^3, best of "
            f"{peak['repeats']}; numpy {peak['numpy_gflops']:.1f}).",
            "",
            "| model | role | dtype | ORT p50 / p99 / max us | calls/s | torch p50 us | torch/ORT "
            "| GFLOPs | % of peak |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in result["models"]:
            lines.append(
                f"| {r['name']} | {r['role']} | {r['dtype']} | {_f(r['ort_p50_us'])} / "
                f"{_f(r['ort_p99_us'])} / {_f(r['ort_max_us'])} | "
                f"{_f(r['ort_throughput_per_s'])} | {_f(r['torch_p50_us'])} | "
                f"{_f(r['torch_over_ort'], '.2f')} | {_f(r['gflops'], '.4f')} | "
                f"{_f(r['peak_fraction'], '.2f', 100)} |"
            )
        lines.append("")
    if result.get("e2e"):
        e, z, o = result["e2e"], result["zenoh_rtt"], result["runtime_overhead"]
        d = result["e2e_detail"]
        p, w = d["process"], d.get("wakeup_floor") or {}
        lines += [
            f"## End to end (against {d['against']}, {d['duration_s']:g} s)",
            "",
            "| what | p50 | p99 | max | n |",
            "|---|---|---|---|---|",
            f"| scan published -> cmd_wheels arrived | {_f(e['p50_us'])} us | "
            f"{_f(e['p99_us'])} us | {_f(e['max_us'])} us | {e['n']} of {e['scans']} scans |",
            f"| zenoh round trip, same payloads and gaps | {_f(z['p50_us'])} us | "
            f"{_f(z['p99_us'])} us | {_f(z['max_us'])} us | {z['n']} |",
            f"| runtime overhead, e2e - rtt | {_f(o['p50_us'])} us | {_f(o['p99_us'])} us "
            "(tails of different messages) | | |",
            f"| data age at actuation (runtime: scan in -> command out) | "
            f"{_f(d['data_age']['p50_us'])} us | {_f(d['data_age']['p99_us'])} us | | |",
            f"| wake-up floor: an idle process's sleep lateness, 10 Hz | {_f(w.get('p50_us'))} us "
            f"| {_f(w.get('p99_us'))} us | {_f(w.get('max_us'))} us | {w.get('n', 0)} |",
            "",
            "| loop | rate Hz (target) | jitter p50 / p99 / max us | work p50 / p99 us "
            "| overruns | ticks |",
            "|---|---|---|---|---|---|",
        ]
        for name, row in d["loops"].items():
            lines.append(
                f"| {name} | {_f(row['rate_hz'], '.2f')} ({_f(row['target_hz'], '.0f')}) | "
                f"{_f(row['jitter_p50_us'])} / {_f(row['jitter_p99_us'])} / "
                f"{_f(row['jitter_max_us'])} | {_f(row['work_p50_us'])} / "
                f"{_f(row['work_p99_us'])} | {row['overruns']} | {row['ticks']} |"
            )
        zero = d.get("zero_after_scans_stop_s")
        inf = d.get("inference_ms", {})
        lines += [
            "",
            "Inference inside the runtime, p50 / p99 ms: "
            + "; ".join(
                f"{role} {_f(inf.get(f'{role}_p50_ms'), '.3f')} / "
                f"{_f(inf.get(f'{role}_p99_ms'), '.3f')}"
                for role in ("pew", "hl", "ll")
            )
            + " ('-': that model did not run, e.g. the LL while only rotations were chosen).",
            f"Runtime process: CPU {_f(p['cpu_percent'], '.1f')} % of one core, RSS "
            f"{_f(p['rss_mb'], '.1f')} MB, peak RSS {_f(p['peak_rss_mb'], '.1f')} MB."
            + (f" Last scan -> zero command: {zero:.3f} s." if zero is not None else ""),
            "",
            "Targets: runtime overhead p50 < 300 us: "
            + _verdict(o["p50_us"], TARGETS["runtime_overhead_p50_us"])
            + "; LL jitter p99 < 2 ms: "
            + _verdict(d["loops"].get("ll", {}).get("jitter_p99_us"), TARGETS["ll_jitter_p99_us"])
            + " (an idle process's wake-up p99 in the same window: "
            + f"{_f(w.get('p99_us'))} us).",
            *_trace_lines(d.get("tick_trace")),
            "Runtime loop settings: "
            + (
                ", ".join(f"{k} = {_setting(d['runtime_loops'].get(k))}" for k in LOOP_SETTINGS)
                if d.get("runtime_loops")
                else "those of the runtime source tree it ran from"
            )
            + ".",
            "",
        ]
    for note in result.get("notes", []):
        lines.append(f"* {note}")
    return "\n".join(lines).rstrip() + "\n"


def _trace_lines(trace: dict[str, Any] | None) -> list[str]:
    """The stage table of ``--trace`` (``pew_runtime.node.tick_trace.stage_table``)."""
    if trace is None:
        return []
    if "error" in trace or not trace.get("stages"):
        return [f"Tick trace: {trace.get('error', 'no scan went through every stage')}.", ""]
    inside = trace["in_runtime"]
    lines = [
        f"Where a scan's time goes ({trace['n']} scans through every stage of a claimed LL tick, "
        f"of {trace['of']} traced): in the runtime {_f(inside['p50_us'])} us p50, "
        f"{_f(inside['p90_us'])} us p90.",
        "",
        "| stage | p50 us | p90 us |",
        "|---|---|---|",
    ]
    for name, row in trace["stages"].items():
        lines.append(f"| {name} | {_f(row['p50_us'])} | {_f(row['p90_us'])} |")
    return [*lines, ""]


LOOP_SETTINGS = ("ll_prewarm_s", "ll_spin_s", "ll_rewarm_s", "cpus", "gil_switch_interval_s")


def _setting(value: Any) -> str:
    return str(list(value)) if isinstance(value, tuple | list) else str(value)


def _verdict(value: float | None, target: float) -> str:
    if value is None:
        return "not measured"
    return f"{'met' if value < target else 'NOT met'} ({value:.0f} us)"


def histogram_png(result: dict[str, Any], path: Path) -> str | None:
    """Latency histograms; returns why it was skipped, or None when written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        return "matplotlib is not installed: no PNG written"
    trace = (result.get("e2e_detail") or {}).get("tick_trace") or {}
    traced = bool(trace.get("stages"))
    panels = int(bool(result.get("e2e"))) + int(bool(result.get("models"))) + int(traced)
    fig, axes = plt.subplots(1, max(panels, 1), figsize=(6.5 * max(panels, 1), 4.2))
    axes = list(axes) if panels > 1 else [axes]
    i = 0
    if result.get("e2e"):
        ax, samples = axes[i], result["e2e_detail"]["samples"]
        i += 1
        data = [(samples["e2e_us"], "scan -> cmd_wheels"), (samples["zenoh_rtt_us"], "zenoh rtt")]
        if samples.get("wakeup_floor_us"):  # the machine's floor, same window
            data.append((samples["wakeup_floor_us"], "idle process wake-up lateness"))
        import numpy as np

        flat = [v for s, _ in data for v in s if v > 0]
        if flat:
            bins = np.geomspace(max(min(flat), 1.0), max(flat) * 1.01, 50)
            for s, label in data:
                ax.hist(s, bins=bins, alpha=0.6, label=f"{label} (n={len(s)})")
            ax.set_xscale("log")
            # Under two decades matplotlib labels the minor ticks too, on top of each other.
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("latency (us, log)")
        ax.set_ylabel("messages")
        ax.set_title(
            f"end to end, zenoh round trip, wake-up floor ({result['e2e_detail']['against']})"
        )
        ax.legend()
    if traced:
        _trace_panel(axes[i], trace, result["zenoh_rtt"]["p50_us"])
        i += 1
    if result.get("models"):
        ax = axes[i]
        rows = result["models"]
        samples = [r["samples_us"] for r in rows]
        ax.boxplot(samples, orientation="horizontal", whis=(1, 99), showfliers=False)
        ax.set_yticks(range(1, len(rows) + 1), [f"{r['name']} ({r['dtype']})" for r in rows])
        ax.set_xscale("log")
        ax.set_xlabel("onnxruntime batch-1 latency (us, log; whiskers p1-p99)")
        ax.set_title("models")
    load = result["machine"]["load_average"][0]
    fig.suptitle(f"pew-nav bench, {result['machine']['cpu_model']}, load {load:.2f}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def _trace_panel(ax: Any, trace: dict[str, Any], rtt_p50_us: float | None) -> None:
    """``--trace``: the p50 of each leg of scan -> cmd_wheels as one stacked bar, the two
    zenoh legs grey, beside the echo's round trip (what the runtime's share is taken from)."""
    legs = trace["stages"]
    cmap = __import__("matplotlib").colormaps["tab10"]
    left = 0.0
    for k, (name, row) in enumerate(legs.items()):
        width = row["p50_us"]
        outside = {"sent": "0.65", "published": "0.82"}.get(name.split(" ")[0])  # zenoh legs
        colour = outside or cmap((k - 1) % 10)
        ax.barh(1, width, left=left, color=colour, edgecolor="white", label=name)
        if width > 25:
            ax.text(left + width / 2, 1, f"{width:.0f}", ha="center", va="center", fontsize=7)
        left += width
    if rtt_p50_us is not None:
        ax.barh(0, rtt_p50_us, color="0.45")
        ax.text(rtt_p50_us / 2, 0, f"{rtt_p50_us:.0f}", ha="center", va="center", fontsize=7,
                color="white")  # fmt: skip
    ax.set_yticks([0, 1], ["zenoh rtt (echo)", "scan -> cmd_wheels"])
    ax.set_xlabel("us, p50 of each leg (they do not add up to the e2e p50 exactly)")
    ax.set_title(f"where a scan's time goes ({trace['n']} traced scans)")
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3)


# ----------------------------------------------------------------------------------------------
# Command
# ----------------------------------------------------------------------------------------------


def run(args: argparse.Namespace, argv: list[str]) -> int:
    from datetime import UTC, datetime

    from benchmarks import bench_models as bm

    _check(args)
    try:
        read_manifest(args.models)
    except ModelError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    machine = machine_info()
    machine["versions"]["torch"] = bm.torch_version()
    result: dict[str, Any] = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": " ".join(["pew-nav", "bench", *argv]),
        "label": args.label,
        "quick": args.quick,
        "machine": machine,
        "models": [],
        "notes": [],
    }
    if not bm.thread_settings(args.threads)["torch_available"]:
        result["notes"].append("torch is not installed: torch_* figures are null")
    with tempfile.TemporaryDirectory(prefix="pew_bench_extras_") as tmp:
        extras = args.extras_dir or Path(tmp)
        try:
            if args.only in (None, "models"):
                rows, peak, threads = models_phase(args, extras)
                result.update(models=rows, peak=peak, threads=threads)
                if args.quick and not args.no_extras:
                    result["notes"].append("--quick: no PEW full export (int8 variants only)")
            if args.only in (None, "e2e"):
                e2e = e2e_phase(args)
                result["e2e_detail"] = e2e
                result["e2e"] = e2e["e2e"]
                result["zenoh_rtt"] = e2e["zenoh_rtt"]
                result["runtime_overhead"] = e2e["runtime_overhead"]
                result["loops"] = e2e["loops"]
        except (ModelError, RuntimeError, OSError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            print(f"{PROG}: error: {first}", file=sys.stderr)
            rest = str(exc).strip().splitlines()[1:]
            if rest:
                print("\n".join(rest), file=sys.stderr)
            return 1
    result["load_average_end"] = list(os.getloadavg())
    report = markdown(result)
    print(report)
    if args.png:
        skipped = histogram_png(result, args.png)
        if skipped:
            _say(f"{PROG}: {skipped}")
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return guard(PROG, lambda: run(build_parser().parse_args(argv), argv))


if __name__ == "__main__":
    sys.exit(main())

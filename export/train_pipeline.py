"""``pew-nav train pipeline``: every stage from nothing to evaluated, exported models.

Stages, in order: the PEW data set, the PEW model, the LL, the three HLs (pew-hrl, hl-lidar,
hl-lidar-rgb), the two baselines (ddpg-flat, ddqn-discrete), the ONNX export of all of them, and
the evaluation on the validation worlds (selection data: the test worlds stay for reporting,
``pew-nav eval --worlds test`` on the result).

Resumable at two levels: a finished stage leaves ``<out>/stages/<stage>.json`` (its wall time
and outputs) and is skipped when run again; an interrupted training stage resumes from its own
checkpoint, as every trainer does. A stage's wall time is summed over its attempts: a running
stage rewrites ``<out>/stages/<stage>.partial.json`` every ``HEARTBEAT_S``, so even a process
that is killed outright (at a job's time limit, say) loses at most that much of the measured
total.

Each stage runs through the same ``main`` as its own ``pew-nav`` subcommand, so the pipeline
adds no second code path. It lives in ``export`` because it ends with the export, and
``export`` is the layer allowed to import training.
"""

from __future__ import annotations

import json
import shutil
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pew_runtime.cli.args import Parser, UsageError, error, guard

PROG = "pew-nav train pipeline"
HEARTBEAT_S = 30.0  # how often a running stage records its elapsed time


@dataclass(frozen=True)
class PipelinePreset:
    """The preset of every stage, and the size of the closing evaluation."""

    data: str
    pew: str
    ll: str
    hl: str
    flat: str
    eval_worlds: str
    eval_bins: str
    eval_episodes: int
    # The turn-back rule for the HLs: how the shipped HLs were trained (docs/results.md, "Why
    # PEW adds little: the HL experiments on val", point 2: val success 0.46 -> 0.66); not in
    # the paper, so off for it.
    no_turn_back: bool = False


PRESETS = {
    "ci": PipelinePreset("ci", "ci", "ci", "ci", "ci", "val-00", "2-5", 2),
    "default": PipelinePreset(
        "default", "default", "default", "default", "default", "val", "2-5,5-8,8-10", 50, True
    ),
    "paper": PipelinePreset(
        "paper", "paper", "paper", "paper", "paper", "val", "2-5,5-8,8-10", 100
    ),
}
HL_STAGES = ("pew-hrl", "hl-lidar", "hl-lidar-rgb")
FLAT_STAGES = ("ddpg-flat", "ddqn-discrete")
STAGES = ("pew-data", "pew", "ll", *HL_STAGES, *FLAT_STAGES, "export", "eval")
# Checkpoint file names the export and the evaluation harness expect (training.evaluation.evaluate).
CHECKPOINT_NAMES = {
    "pew": "pew_lite.pt",
    "ll": "ll.pt",
    "pew-hrl": "pew_hrl.pt",
    "hl-lidar": "hl_lidar.pt",
    "hl-lidar-rgb": "hl_lidar_rgb.pt",
    "ddpg-flat": "ddpg_flat.pt",
    "ddqn-discrete": "ddqn_discrete.pt",
}


def stage_commands(p: PipelinePreset, out: Path, seed: int) -> dict[str, list[str]]:
    """Each stage's argv for ``pew-nav train`` / ``export`` / ``eval``."""
    runs, ck, models = out / "runs", out / "checkpoints", out / "models"
    data = str(out / "data" / "pew")
    cmds = {
        "pew-data": ["pew-data", "--preset", p.data, "--out", data],
        "pew": ["pew", "--preset", p.pew, "--data", data, "--out", str(runs / "pew")],
        "ll": ["ll", "--preset", p.ll, "--out", str(runs / "ll"), "--seed", str(seed)],
    }
    for m in HL_STAGES:
        cmds[m] = [m, "--preset", p.hl, "--out", str(runs / m), "--seed", str(seed)]
        cmds[m] += ["--ll", str(ck / "ll.pt"), "--pew", str(ck / "pew_lite.pt")]
        cmds[m] += ["--no-turn-back"] if p.no_turn_back else []
    for m in FLAT_STAGES:
        cmds[m] = [m, "--preset", p.flat, "--out", str(runs / m), "--seed", str(seed)]
    cmds["export"] = ["--checkpoints", str(ck), "--out", str(models), "--data", data]
    cmds["eval"] = [
        "--methods",
        ",".join((*HL_STAGES, *FLAT_STAGES)),
        "--models",
        str(models),
        "--worlds",
        p.eval_worlds,
        "--bins",
        p.eval_bins,
        "--episodes",
        str(p.eval_episodes),
        "--json",
        str(out / "eval" / "results.json"),
        "--md",
        str(out / "eval" / "results.md"),
    ]
    return cmds


def _runner(stage: str) -> Callable[[list[str]], int]:
    if stage == "export":
        from export.cli import main as export_main

        return export_main
    if stage == "eval":
        from training.eval_cli import main as eval_main

        return eval_main
    from training.cli import main as train_main

    return train_main


class StageClock:
    """A stage's wall time over all its attempts, kept on disk while the stage runs.

    ``<stage>.partial.json`` holds the seconds spent by earlier, unfinished attempts plus the
    current one (rewritten every ``HEARTBEAT_S`` by a daemon thread and once more on the way
    out), so a rerun after any interruption continues the sum instead of starting from zero.
    """

    def __init__(self, done_dir: Path, stage: str) -> None:
        self.path = done_dir / f"{stage}.partial.json"
        earlier = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.earlier_s = float(earlier.get("wall_s", 0.0))
        self.attempts = int(earlier.get("attempts", 0)) + 1
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True, name=f"clock-{stage}")

    @property
    def this_run_s(self) -> float:
        return time.perf_counter() - self._t0

    @property
    def total_s(self) -> float:
        return self.earlier_s + self.this_run_s

    def _write(self) -> None:
        tmp = self.path.with_suffix(".tmp")  # atomic: a kill mid-write keeps the last value
        tmp.write_text(json.dumps({"wall_s": self.total_s, "attempts": self.attempts}) + "\n")
        tmp.replace(self.path)

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            self._write()

    def __enter__(self) -> StageClock:
        self._write()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._write()

    def finish(self) -> None:
        """The stage is done: its marker holds the total, the partial record goes."""
        self.path.unlink(missing_ok=True)


def run_pipeline(
    preset: str, out: Path, seed: int = 0, only: tuple[str, ...] = (), echo=print
) -> dict[str, float]:
    """Run (or resume) every stage; returns each stage's wall time in this run, in seconds (0
    if skipped). The stage markers hold each stage's total over all its attempts."""
    p = PRESETS[preset]
    out = Path(out)
    done_dir, ck = out / "stages", out / "checkpoints"
    done_dir.mkdir(parents=True, exist_ok=True)
    ck.mkdir(parents=True, exist_ok=True)
    cmds = stage_commands(p, out, seed)
    walls: dict[str, float] = {}
    for stage in STAGES:
        marker = done_dir / f"{stage}.json"
        if (only and stage not in only) or marker.exists():
            walls[stage] = 0.0
            if marker.exists():
                echo(f"[{stage}] done earlier ({json.loads(marker.read_text())['wall_s']:.0f} s)")
            continue
        echo(f"[{stage}] pew-nav ... {' '.join(cmds[stage])}")
        with StageClock(done_dir, stage) as clock:
            rc = _runner(stage)(cmds[stage])
        wall = clock.this_run_s
        if rc != 0:
            raise RuntimeError(f"stage {stage} failed (exit {rc}) after {wall:.0f} s")
        if stage in CHECKPOINT_NAMES:
            src = out / "runs" / stage / "checkpoint.pt"
            shutil.copy2(src, ck / CHECKPOINT_NAMES[stage])
        if stage == "export":  # the models directory holds both, as models/ does
            (out / "models").mkdir(exist_ok=True)
            for pt in sorted(ck.glob("*.pt")):
                shutil.copy2(pt, out / "models" / pt.name)
        record = {"wall_s": clock.total_s, "attempts": clock.attempts, "argv": cmds[stage]}
        marker.write_text(json.dumps(record) + "\n")
        clock.finish()
        walls[stage] = wall
        echo(
            f"[{stage}] {wall:.0f} s"
            + (f" ({clock.total_s:.0f} s in all)" if clock.earlier_s else "")
        )
    totals = stage_totals(out)
    echo("stage wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in totals.items()))
    echo(
        f"total this run: {sum(walls.values()):.0f} s; all stages, all runs: "
        f"{sum(totals.values()):.0f} s; models in {out / 'models'}, val results in {out / 'eval'}"
    )
    return walls


def stage_totals(out: Path) -> dict[str, float]:
    """Each finished stage's wall time over all its attempts, from its marker, in stage order."""
    done_dir = Path(out) / "stages"
    totals = {}
    for stage in STAGES:
        marker = done_dir / f"{stage}.json"
        if marker.exists():
            totals[stage] = float(json.loads(marker.read_text())["wall_s"])
    return totals


def _parser() -> Parser:
    parser = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="default",
        help="every stage's preset (ci: minutes, for tests; default; paper)",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/pipeline"), help="run directory")
    parser.add_argument("--seed", type=int, default=0, help="seed of every trainer (default 0)")
    parser.add_argument(
        "--only",
        help=f"comma-separated stages to run (others are skipped), from: {', '.join(STAGES)}",
    )
    return parser


def _run(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    only = tuple(s for s in (args.only or "").split(",") if s)
    unknown = [s for s in only if s not in STAGES]
    if unknown:
        raise UsageError(f"unknown stage(s) {', '.join(unknown)}")
    try:
        run_pipeline(args.preset, args.out, args.seed, only)
    except (RuntimeError, FileNotFoundError, ValueError) as exc:
        error(PROG, exc)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: _run(argv))


if __name__ == "__main__":
    sys.exit(main())

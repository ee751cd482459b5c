"""What the safety layer adds to an LL tick: the shipped LL's ONNX run alone, the shield's
check alone, and the LL wrapped in ``ShieldedModel`` (``navigation.shield = true``), batch 1
as on the robot, interleaved call by call.

Run: ``python benchmarks/bench_shield.py [--models models] [--calls 1000] [--runs 5]``; prints
the CPU, then per kind of call the median over runs of each run's median, mean and p99
microseconds per call:

* ``ll``: the ONNX call alone;
* ``check (kept)``: ``DWAController.shield`` on the LL's command for a scan where it keeps
  the command: the admissibility check of one command against one scan, and nothing else;
* ``check + fallback``: the same call where it replaces the command (the check, then the
  dynamic window rolled out for the nearest admissible candidate);
* ``ll + shield``: ``ShieldedModel.run``, what the runtime's LL tick calls.

Only the public calls are timed, so the same file times any version of the shield. The LL
keeps about half the commands, so the median of ``ll + shield`` sits where the kept calls end
and the replaced ones begin, and moves with small shifts of either; its mean does not.
Observations are synthetic LL observations: returns 0.3-3 m away in half the beams (the rest
at range), random subgoals within 2 m and random wheel speeds, so the check has points near
every arc and refuses about half the commands.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from pew_runtime.contract.dwa import DWAConfig, ShieldedModel
from pew_runtime.contract.models import load_model
from pew_runtime.contract.observation import ll_observation
from pew_runtime.contract.spec import Spec


def _observations(spec: Spec, n: int, rng: np.random.Generator) -> np.ndarray:
    """Synthetic LL observations (see the module docstring)."""
    scans = rng.uniform(0.3, 3.0, size=(n, spec.lidar.beams)).astype(np.float32)
    far = rng.random((n, spec.lidar.beams)) < 0.5
    scans[far] = spec.lidar.range_max
    polar = np.stack([rng.uniform(0.3, 2.0, n), rng.uniform(-np.pi, np.pi, n)], axis=1)
    wheels = rng.uniform(-1, 1, size=(n, 2)) * spec.robot.max_wheel_speed
    return ll_observation(scans, polar, wheels, spec).astype(np.float32)


def cpu_name() -> str:
    """The CPU's model name as ``lscpu`` gives it (``/proc/cpuinfo``), else the platform's."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def one_run(plain, shielded: ShieldedModel, obs: np.ndarray) -> dict[str, list[float]]:
    """Seconds per call of each kind, every observation once. The calls for one observation
    are interleaved in an order that rotates from one observation to the next, so that no
    kind always runs on caches the one before it warmed."""
    ctrl = shielded.controller
    commands = [plain.run(obs=row[None])["wheel_speeds"] for row in obs]
    kept = [
        np.array_equal(ctrl.shield(row[None], c), c) for row, c in zip(obs, commands, strict=True)
    ]
    times: dict[str, list[float]] = {
        "ll": [],
        "check (kept)": [],
        "check + fallback": [],
        "ll + shield": [],
    }
    for i, (row, command, keeps) in enumerate(zip(obs, commands, kept, strict=True)):
        x = row[None]
        for j in (i % 3, (i + 1) % 3, (i + 2) % 3):
            t0 = time.perf_counter()
            if j == 0:
                plain.run(obs=x)
            elif j == 1:
                ctrl.shield(x, command)
            else:
                shielded.run(obs=x)
            dt = time.perf_counter() - t0
            kind = ("ll", "check (kept)" if keeps else "check + fallback", "ll + shield")[j]
            times[kind].append(dt)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=Path("models"))
    p.add_argument("--calls", type=int, default=1000)
    p.add_argument("--runs", type=int, default=5)
    args = p.parse_args(argv)
    spec = Spec()
    plain = load_model(args.models / "ll.onnx", "ll", spec)
    shielded = ShieldedModel(plain, spec, DWAConfig())
    obs = _observations(spec, args.calls, np.random.default_rng(0))
    runs = [one_run(plain, shielded, obs) for _ in range(args.runs)]
    print(f"CPU: {cpu_name()}; {args.runs} runs of {args.calls} calls, batch 1")
    med: dict[str, float] = {}
    mean: dict[str, float] = {}
    for kind in runs[0]:
        medians = [float(np.median(r[kind])) * 1e6 for r in runs]
        p99s = [float(np.percentile(r[kind], 99)) * 1e6 for r in runs]
        med[kind] = float(np.median(medians))
        mean[kind] = float(np.median([np.mean(r[kind]) * 1e6 for r in runs]))
        print(
            f"{kind:17s} median {med[kind]:7.1f} us (runs {min(medians):.1f}-{max(medians):.1f})"
            f"   mean {mean[kind]:7.1f} us   p99 {np.median(p99s):7.1f} us"
            f"   calls per run {len(runs[0][kind])}"
        )
    print(
        f"shield adds {med['ll + shield'] - med['ll']:.1f} us per LL call (median), "
        f"{mean['ll + shield'] - mean['ll']:.1f} us (mean)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

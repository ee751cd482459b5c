"""What the safety layer adds to an LL tick: the shipped LL's ONNX run alone, the shield's
check alone, and the LL wrapped in ``ShieldedModel`` (``navigation.shield = true``), batch 1
as on the robot, interleaved call by call.

Run: ``python benchmarks/bench_shield.py [--models models] [--calls 1000] [--runs 5]``; prints
the CPU, then per kind of call the median over runs of each run's median and p99
microseconds per call:

* ``ll``: the ONNX call alone;
* ``check (kept)``: ``DWAController.shield`` on the LL's command for a scan where it keeps
  the command: the admissibility check of one command against one scan, and nothing else;
* ``check + fallback``: the same call where it replaces the command (the check, then the
  dynamic window rolled out for the nearest admissible candidate);
* ``ll + shield``: ``ShieldedModel.run``, what the runtime's LL tick calls.

Only the public calls are timed, so the same file times any version of the shield.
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
    """Seconds per call of each kind, every observation once, the calls interleaved."""
    ctrl = shielded.controller
    times: dict[str, list[float]] = {
        "ll": [],
        "check (kept)": [],
        "check + fallback": [],
        "ll + shield": [],
    }
    for row in obs:
        x = row[None]
        t0 = time.perf_counter()
        a = plain.run(obs=x)["wheel_speeds"]
        t1 = time.perf_counter()
        b = ctrl.shield(x, a)
        t2 = time.perf_counter()
        shielded.run(obs=x)
        t3 = time.perf_counter()
        times["ll"].append(t1 - t0)
        times["check (kept)" if np.array_equal(a, b) else "check + fallback"].append(t2 - t1)
        times["ll + shield"].append(t3 - t2)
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
    for kind in runs[0]:
        medians = [float(np.median(r[kind])) * 1e6 for r in runs]
        p99s = [float(np.percentile(r[kind], 99)) * 1e6 for r in runs]
        med[kind] = float(np.median(medians))
        print(
            f"{kind:17s} median {med[kind]:7.1f} us (runs {min(medians):.1f}-{max(medians):.1f})"
            f"   p99 {np.median(p99s):7.1f} us   calls per run {len(runs[0][kind])}"
        )
    print(f"shield adds {med['ll + shield'] - med['ll']:.1f} us per LL call (median)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

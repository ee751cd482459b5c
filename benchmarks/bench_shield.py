"""What the safety layer adds to an LL tick: the shipped LL's ONNX run alone, and wrapped in
``ShieldedModel`` (``navigation.shield = true``), batch 1 as on the robot, interleaved.

Run: ``python benchmarks/bench_shield.py [--models models] [--calls 2000]``; prints median and
p99 microseconds per call for both and their difference. Observations are synthetic LL
observations: returns 0.3-3 m away in half the beams (the rest at range), random subgoals
within 2 m and random wheel speeds, so the check has points near every arc.
"""

from __future__ import annotations

import argparse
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=Path("models"))
    p.add_argument("--calls", type=int, default=2000)
    args = p.parse_args(argv)
    spec = Spec()
    plain = load_model(args.models / "ll.onnx", "ll", spec)
    shielded = ShieldedModel(plain, spec, DWAConfig())
    obs = _observations(spec, args.calls, np.random.default_rng(0))
    times: dict[str, list[float]] = {"ll": [], "ll + shield": []}
    changed = 0
    for row in obs:
        x = row[None]
        t0 = time.perf_counter()
        a = plain.run(obs=x)["wheel_speeds"]
        t1 = time.perf_counter()
        b = shielded.run(obs=x)["wheel_speeds"]
        t2 = time.perf_counter()
        times["ll"].append(t1 - t0)
        times["ll + shield"].append(t2 - t1)
        changed += not np.array_equal(a, b)
    med = {k: float(np.median(v)) * 1e6 for k, v in times.items()}
    for k, v in times.items():
        print(f"{k:12s} median {med[k]:8.1f} us   p99 {np.percentile(v, 99) * 1e6:8.1f} us")
    print(f"shield adds {med['ll + shield'] - med['ll']:.1f} us per call (median)")
    print(f"commands changed by the shield: {changed} of {len(obs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

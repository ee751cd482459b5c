"""PEW data generation throughput (target: >= 50 samples/s on this machine), with a breakdown.

    python benchmarks/bench_pew_data.py [--samples 400]

Prints the machine load too: figures from a busy machine are not comparable to a quiet one.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from pew_runtime.contract.observation import occupancy_view
from pew_runtime.contract.spec import DEFAULT_SPEC
from training.pew.data import PewDataConfig, WorldSampler, generate
from training.pew.labels import pew_labels


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    spec = DEFAULT_SPEC
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")

    sampler = WorldSampler(1000, spec)
    rng = np.random.default_rng(0)
    poses = sampler.nav.sample_free_poses(rng, 100, 0.05)
    t = {"render (pybullet)": [], "render (raycast, used)": [], "scan": [], "labels": []}
    sampler.camera(poses[:1])  # numba compiles (or loads its cache) once
    for pose in poses:
        t0 = time.perf_counter()
        sampler.sim.reset(tuple(pose))
        sampler.sim.camera()
        t1 = time.perf_counter()
        sampler.camera(pose[None])
        t2 = time.perf_counter()
        scan = sampler.sim.scan()
        occupancy_view(scan, spec.lidar, spec.occupancy)
        t3 = time.perf_counter()
        pew_labels(pose[None], sampler.nav.backend.cast, sampler.nav.is_blocked, spec)
        t4 = time.perf_counter()
        t["render (pybullet)"].append(t1 - t0)
        t["render (raycast, used)"].append(t2 - t1)
        t["scan"].append(t3 - t2)
        t["labels"].append(t4 - t3)
    sampler.close()
    for k, v in t.items():
        print(f"{k:>22}: median {1e3 * np.median(v):6.2f} ms per sample")

    with tempfile.TemporaryDirectory() as tmp:
        cfg = PewDataConfig(
            out=tmp, samples=args.samples, worlds=2, val_samples=40, val_worlds=1, shard_size=200
        )
        t0 = time.perf_counter()
        generate(cfg, spec, progress=False, workers=args.workers)
        dt = time.perf_counter() - t0
    total = args.samples + 40
    print(
        f"end to end, {args.workers} worker(s) (worlds built, shards compressed and written): "
        f"{total / dt:.1f} samples/s"
    )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

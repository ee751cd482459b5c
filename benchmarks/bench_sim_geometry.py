"""The pybullet robot's cost per world, with the world built as boxes and as meshes, side by side.

For each world prints medians over ``--repeats`` of: building the sim, one 0.1 s physics step, one
360-beam scan, one camera image and one contact check, for ``geometry="boxes"`` (multibodies of box
links) and ``geometry="mesh"`` (sim_bridge.bridge.static_mesh), the mesh's speed-up on each, and the
simulated seconds per wall second of the bridge's lockstep loop (a 0.1 s step and a scan every
control period, an image every second one: the 5 Hz camera).

Run: ``.venv/bin/python benchmarks/bench_sim_geometry.py [--worlds val-00,val-scan-00]
[--repeats 5] [--calls 20]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from sim_bridge.bridge.pybullet_sim import PybulletSim
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.catalog import load_world

OPS = ("build", "step", "scan", "camera", "contact")


def _ms_per_call(fn: Callable[[], object], calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1000.0


def _free_poses(world, n: int) -> list[tuple[float, float, float]]:
    backend = GridWorldBackend.from_world(world)
    rng = np.random.default_rng(0)
    poses = []
    while len(poses) < n:
        x, y = rng.uniform(0.3, world.size_m[0] - 0.3), rng.uniform(0.3, world.size_m[1] - 0.3)
        if not backend.collides(np.array([[x, y]]), margin=0.1)[0]:
            poses.append((float(x), float(y), float(rng.uniform(-np.pi, np.pi))))
    return poses


def measure(world, geometry: str, calls: int, poses) -> dict[str, float]:
    start = time.perf_counter()
    with PybulletSim(world, geometry=geometry) as sim:
        out = {"build": (time.perf_counter() - start) * 1000.0}
        pose = iter(poses * calls)

        def place() -> None:  # a fresh free pose per call: no cache of the last frame helps
            sim.reset(next(pose))

        def drive() -> None:  # from a free pose, so the step is driving, not pushing a wall
            place()
            sim.set_wheel_speeds(3.0, 2.0)
            sim.step(0.1)

        out["step"] = _ms_per_call(drive, calls)
        out["scan"] = _ms_per_call(lambda: (place(), sim.scan()), calls)
        out["camera"] = _ms_per_call(lambda: (place(), sim.camera()), calls)
        out["contact"] = _ms_per_call(lambda: (place(), sim.in_collision()), calls)
        out["place"] = _ms_per_call(place, calls)
    for op in ("step", "scan", "camera", "contact"):
        out[op] -= out["place"]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", default="val-00,val-scan-00", help="comma-separated")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--calls", type=int, default=20, help="calls per timed op")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.calls < 1:
        parser.error("--repeats and --calls must be >= 1")
    for name in args.worlds.split(","):
        world = load_world(name)
        poses = _free_poses(world, 10)
        runs = {g: [] for g in ("boxes", "mesh")}
        for _ in range(args.repeats):  # interleaved, so drift in machine load hits both
            for geometry, rows in runs.items():
                rows.append(measure(world, geometry, args.calls, poses))
        med = {
            g: {op: statistics.median(r[op] for r in rows) for op in OPS}
            for g, rows in runs.items()
        }
        print(f"\n{name}: {len(world.boxes)} boxes, median of {args.repeats} x {args.calls} calls")
        print(f"{'ms':>10} {'boxes':>9} {'mesh':>9} {'speed-up':>9}")
        for op in OPS:
            b, m = med["boxes"][op], med["mesh"][op]
            print(f"{op:>10} {b:9.3f} {m:9.3f} {b / m:8.2f}x")
        for geometry, m in med.items():
            period_ms = m["step"] + m["scan"] + m["contact"] + m["camera"] / 2.0
            print(f"{geometry:>10}: lockstep loop ~{100.0 / period_ms:.1f}x real time (sim only)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Throughput of the two simulation backends on a 12 x 10 m flat with rooms and furniture.

Prints, all measured in this run, medians over repeats:

(a) fast backend robot-steps/s for a batch of robots (360-beam lidar + collision + kinematics);
(b) pybullet robot-steps/s (one 0.1 s physics step + a 360-beam ``rayTestBatch`` scan), and the
    ratio (a) / (b);
(c) the pybullet bridge simulator's real-time factor at the 10 Hz control period with the lidar
    every step and the camera at 5 Hz.

Run: ``.venv/bin/python benchmarks/bench_sim.py [--robots 64] [--repeats 7]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numba
import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.bridge.pybullet_sim import PybulletSim
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.floorplan import Box, World

WALL = 0.1


def _wall(x0: float, y0: float, x1: float, y1: float) -> Box:
    """An axis-aligned wall from (x0, y0) to (x1, y1) along its centre line."""
    return Box(
        cx=(x0 + x1) / 2,
        cy=(y0 + y1) / 2,
        hx=max(abs(x1 - x0) / 2, WALL / 2),
        hy=max(abs(y1 - y0) / 2, WALL / 2),
        height=2.5,
        color=(0.85, 0.85, 0.8),
    )


def bench_world() -> World:
    """12 x 10 m: outer walls, four rooms joined by door gaps, 12 pieces of furniture."""
    w, h = 12.0, 10.0
    e = WALL / 2
    walls = [
        _wall(0, e, w, e),
        _wall(0, h - e, w, h - e),
        _wall(e, 0, e, h),
        _wall(w - e, 0, w - e, h),
        # Interior walls with 1 m door gaps.
        _wall(6.0, 0, 6.0, 3.0),
        _wall(6.0, 4.0, 6.0, 10.0),
        _wall(0, 5.0, 2.0, 5.0),
        _wall(3.0, 5.0, 6.0, 5.0),
        _wall(6.0, 6.0, 9.0, 6.0),
        _wall(10.0, 6.0, 12.0, 6.0),
    ]
    rng = np.random.default_rng(3)
    furniture = [
        Box(
            cx=float(rng.uniform(1.0, 11.0)),
            cy=float(rng.uniform(1.0, 9.0)),
            hx=float(rng.uniform(0.2, 0.5)),
            hy=float(rng.uniform(0.2, 0.4)),
            yaw=float(rng.uniform(0, np.pi)),
            height=float(rng.uniform(0.5, 1.2)),
            color=tuple(float(c) for c in rng.uniform(0.2, 0.9, 3)),
            kind="furniture",
        )
        for _ in range(12)
    ]
    return World("bench-12x10", None, (w, h), tuple(walls + furniture))


def free_poses(
    backend: GridWorldBackend, n: int, seed: int = 0, clearance: float = 0.05
) -> np.ndarray:
    """``n`` random poses with at least ``clearance`` between the robot and any obstacle."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        pose = np.array([rng.uniform(0.5, 11.5), rng.uniform(0.5, 9.5), rng.uniform(-np.pi, np.pi)])
        if not backend.collides(pose[None, :2], margin=clearance)[0]:
            out.append(pose)
    return np.stack(out)


def median_seconds(fn: Callable[[], None], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_fast(
    world: World, robots: int, steps: int, repeats: int, threads: int | None = None
) -> float:
    """Robot-steps/s of the fast backend: kinematics + grid lidar + collision per step."""
    backend = GridWorldBackend.from_world(world, threads=threads)
    start = free_poses(backend, robots)
    rng = np.random.default_rng(1)
    wheels = rng.uniform(-1, 1, (steps, robots, 2)) * DEFAULT_SPEC.robot.max_wheel_speed
    backend.step(start, wheels[0], 0.1)  # compile / load the numba cache outside the timing

    def run() -> None:
        poses = start
        for k in range(steps):
            poses, _, collided = backend.step(poses, wheels[k], 0.1)
            # Respawn crashed robots where they started, as an env reset would.
            poses[collided] = start[collided]

    return robots * steps / median_seconds(run, repeats)


def bench_pybullet(world: World, steps: int, repeats: int, camera_every: int = 0) -> float:
    """Control steps/s of ``PybulletSim``: a 0.1 s physics step + a scan (+ camera)."""
    with PybulletSim(world) as sim:
        backend = GridWorldBackend.from_world(world)
        # Drive a 0.5 m radius circle in open space: pushing against a wall would time the
        # contact solver rather than normal driving.
        sim.reset(tuple(free_poses(backend, 1, seed=5, clearance=1.1)[0]))
        sim.set_wheel_speeds(5.0, 8.0)

        def run() -> None:
            for k in range(steps):
                sim.step(0.1)
                sim.scan()
                if camera_every and k % camera_every == 0:
                    sim.camera()

        return steps / median_seconds(run, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    world = bench_world()
    fast = bench_fast(world, args.robots, args.steps, args.repeats)
    fast_serial = bench_fast(world, args.robots, args.steps, args.repeats, threads=1)
    bullet = bench_pybullet(world, args.steps, args.repeats)
    control_period = DEFAULT_SPEC.control.ll_period_s
    camera_every = round(DEFAULT_SPEC.control.ll_rate_hz / DEFAULT_SPEC.camera.rate_hz)
    bridge = bench_pybullet(world, args.steps, args.repeats, camera_every=camera_every)
    rtf = bridge * control_period

    print(f"world {world.name}: {len(world.boxes)} boxes, {DEFAULT_SPEC.lidar.beams} beams")
    print(
        f"(a) fast backend, {args.robots} robots: {fast:,.0f} robot-steps/s with "
        f"{numba.get_num_threads()} numba threads, {fast_serial:,.0f} with 1 (target >= 5,000)"
    )
    print(f"(b) pybullet step + rayTestBatch scan: {bullet:,.0f} robot-steps/s")
    best = max(fast, fast_serial)
    print(f"    ratio fast (best of the two) / pybullet: {best / bullet:.1f}x (target >= 5x)")
    print(
        f"(c) pybullet bridge at {1 / control_period:.0f} Hz, lidar every step, camera at "
        f"{DEFAULT_SPEC.camera.rate_hz:.0f} Hz: {rtf:.1f}x real time (target >= 20x)"
    )


if __name__ == "__main__":
    main()

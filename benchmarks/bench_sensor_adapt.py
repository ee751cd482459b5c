"""Cost of bringing other sensors to the spec's (pew_runtime.node.sensor_adapt), per message.

Prints, measured in this run, the median and p99 per call (and the first call, which builds
the layout's plan) of:

* scans: the spec's own layout (the pass-through check), TurtleBot3 LDS-01 (0..2pi, 360 beams),
  RPLidar A2 (~1,150 beams), Hokuyo UTM-30LX (270 degrees, 1,081 beams), and the LDS-01 with a
  mount offset (the per-scan projection path);
* images: rgb8 at the spec's size (pass-through), bgr8 at the spec's size, rgba8 640x480,
  rgb8 640x480, bgr8 1280x720, rgb8 64x64 (enlarged).

Scans are adapted in zenoh's callback, on the LL's path; images on the camera's thread
(pew_runtime.node.camera).

Run: ``.venv/bin/python benchmarks/bench_sensor_adapt.py [--repeats 2000]``
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.sensor_adapt import ImageAdapter, Mount, ScanAdapter
from pew_runtime.wire.types import Image, Scan


def _time(fn: Callable[[], object], repeats: int) -> tuple[float, float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return first, float(np.median(samples)), float(np.percentile(samples, 99))


def _scan(n: int, angle_min: float, inc: float, rng: np.random.Generator) -> Scan:
    return Scan(1.0, rng.uniform(0.2, 8.0, n).astype(np.float32), angle_min, inc, 0.12, 12.0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=2000)
    args = p.parse_args()
    spec, rng = DEFAULT_SPEC, np.random.default_rng(0)
    lidar = spec.lidar
    scans = {
        "spec layout (pass-through)": (
            Scan.for_spec(1.0, rng.uniform(0.2, 5, lidar.beams), spec),
            Mount(),
        ),
        "TurtleBot3 LDS-01, 0..2pi, 360": (_scan(360, 0.0, 2 * math.pi / 360, rng), Mount()),
        "RPLidar A2, 1147 beams": (_scan(1147, -math.pi, 2 * math.pi / 1147, rng), Mount()),
        "Hokuyo UTM-30LX, 270 deg, 1081": (
            _scan(1081, -0.75 * math.pi, math.radians(0.25), rng),
            Mount(),
        ),
        "LDS-01 mounted 0.1 m back, yaw pi": (
            _scan(360, 0.0, 2 * math.pi / 360, rng),
            Mount(x=-0.1, yaw=math.pi),
        ),
    }
    print(f"scans -> {lidar.beams} spec beams ({args.repeats} calls each)")
    print(f"{'sensor':36s} {'first':>10s} {'p50':>10s} {'p99':>10s}")
    for name, (scan, mount) in scans.items():
        adapter = ScanAdapter(lidar, mount)
        first, p50, p99 = _time(lambda a=adapter, s=scan: a(s), args.repeats)
        print(f"{name:36s} {first * 1e6:8.1f}us {p50 * 1e6:8.1f}us {p99 * 1e6:8.1f}us")

    cam = spec.camera
    images = {
        f"rgb8 {cam.width}x{cam.height} (pass-through)": (cam.height, cam.width, 3, "rgb8"),
        f"bgr8 {cam.width}x{cam.height}": (cam.height, cam.width, 3, "bgr8"),
        "rgba8 640x480": (480, 640, 4, "rgba8"),
        "rgb8 640x480": (480, 640, 3, "rgb8"),
        "bgr8 1280x720": (720, 1280, 3, "bgr8"),
        "rgb8 64x64 (enlarged)": (64, 64, 3, "rgb8"),
    }
    repeats = max(20, args.repeats // 10)
    print(f"\nimages -> rgb8 {cam.width}x{cam.height} ({repeats} calls each)")
    print(f"{'camera':36s} {'first':>10s} {'p50':>10s} {'p99':>10s}")
    for name, (h, w, c, encoding) in images.items():
        image = Image(1.0, rng.integers(0, 256, (h, w, c), dtype=np.uint8), encoding)
        adapter = ImageAdapter(cam)
        first, p50, p99 = _time(lambda a=adapter, i=image: a.rgb(i), repeats)
        print(f"{name:36s} {first * 1e3:8.3f}ms {p50 * 1e3:8.3f}ms {p99 * 1e3:8.3f}ms")


if __name__ == "__main__":
    main()

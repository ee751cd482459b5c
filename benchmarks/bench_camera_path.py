"""The LL's command gaps with a 4K camera: images converted in the deciding tick, or on the
camera's own thread (pew_runtime.node.camera, what the runtime does).

Runs the real-time runtime in process with instant stub models (so the figures are the
runtime's own work), fed at the spec's rates: scans at 10 Hz, odometry at 50 Hz and a 3840x2160
bgr8 image at 5 Hz, offered to the input streams as decoded messages. The odometry is put on the
newest subgoal, so every LL tick finds its subgoal reached and decides (PEW, then HL, then the
LL): the worst case for the camera's cost inside a tick. Prints per mode the gap between
consecutive wheel commands (median, p99, max, in ms), the deciding tick's decision time
(median, max) and how many decisions ran.

Modes: ``in-tick`` holds the camera thread off, so the PEW step of the deciding tick converts
the newest image itself; ``camera-thread`` is the runtime as it runs.

Run: ``python benchmarks/bench_camera_path.py [--seconds 8] [--width 3840 --height 2160]``
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import MonotonicClock
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.types import GoalPose, Image, Message, Odometry, Scan


class _Stub:
    def __init__(self, out: dict[str, np.ndarray]) -> None:
        self.out = out

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        return self.out


class _Outputs:
    def __init__(self) -> None:
        self.commands: list[float] = []
        self.subgoal: tuple[float, float] | None = None

    def put(self, topic: str, msg: Message) -> None:
        if topic == "cmd_wheels":
            self.commands.append(time.perf_counter())
        elif topic == "subgoal":
            self.subgoal = (msg.x, msg.y)

    def close(self) -> None:
        pass


def run_mode(mode: str, seconds: float, width: int, height: int) -> dict[str, Any]:
    spec, cfg, clock = DEFAULT_SPEC, RuntimeConfig(), MonotonicClock()
    models = {
        "pew": _Stub({"pew": np.full((1, 9, 5), 0.5, np.float32)}),
        "hl": _Stub({"action": np.array([4]), "q_values": np.zeros((1, 23), np.float32)}),
        "ll": _Stub({"wheel_speeds": np.array([[1.0, 1.0]], np.float32)}),
    }
    outputs = _Outputs()
    rt = Runtime(models, Inputs.create(spec, cfg, clock), outputs, spec, cfg, clock=clock)
    decide_s: list[float] = []
    decide = rt.decide

    def timed(now: float) -> None:
        t0 = time.perf_counter()
        decide(now)
        decide_s.append(time.perf_counter() - t0)

    rt.decide = timed  # type: ignore[method-assign]
    if mode == "in-tick":
        rt.camera.run = lambda stop, poll_s=0.1: None  # type: ignore[method-assign]
    image = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    ranges = np.full(spec.lidar.beams, 3.0, np.float32)
    stop = threading.Event()

    def feed() -> None:
        dt, k, t0 = 0.02, 0, time.monotonic()
        while not stop.wait(max(0.0, t0 + k * dt - time.monotonic())):
            stamp = round(k * dt, 6)
            x, y = outputs.subgoal or (0.0, 0.0)
            rt.inputs.odom.offer(Odometry(stamp, x, y, 0.0))
            if k % 5 == 0:
                rt.inputs.scan.offer(Scan.for_spec(stamp, ranges, spec))
            if k % 10 == 0:
                rt.inputs.image.offer(Image(stamp, image, "bgr8"))
            k += 1

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    rt.inputs.goal.offer(GoalPose(0.0, 40.0, 0.0))
    with rt:
        if mode == "in-tick":
            rt.camera.threaded = False  # the tick converts the newest image itself
        time.sleep(seconds)
    stop.set()
    feeder.join(2)
    gaps = np.diff(np.array(outputs.commands[5:])) * 1e3
    return {
        "mode": mode,
        "commands": len(outputs.commands),
        "gap_ms_p50": float(np.median(gaps)),
        "gap_ms_p99": float(np.percentile(gaps, 99)),
        "gap_ms_max": float(gaps.max()),
        "decisions": len(decide_s),
        "decide_ms_p50": float(np.median(decide_s) * 1e3) if decide_s else float("nan"),
        "decide_ms_max": float(np.max(decide_s) * 1e3) if decide_s else float("nan"),
        "converted_on_thread": rt.camera.converter_thread,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--width", type=int, default=3840)
    p.add_argument("--height", type=int, default=2160)
    args = p.parse_args()
    print(f"{args.width}x{args.height} bgr8 at 5 Hz, scans 10 Hz, {args.seconds:g} s per mode")
    print(
        f"{'mode':<14} {'commands':>8} {'gap p50':>8} {'gap p99':>8} {'gap max':>8} "
        f"{'decisions':>9} {'decide p50':>10} {'decide max':>10}  converted on"
    )
    for mode in ("in-tick", "camera-thread"):
        r = run_mode(mode, args.seconds, args.width, args.height)
        print(
            f"{mode:<14} {r['commands']:>8} {r['gap_ms_p50']:>8.1f} {r['gap_ms_p99']:>8.1f} "
            f"{r['gap_ms_max']:>8.1f} {r['decisions']:>9} {r['decide_ms_p50']:>10.2f} "
            f"{r['decide_ms_max']:>10.2f}  {r['converted_on_thread'] or '-'}"
        )


if __name__ == "__main__":
    main()

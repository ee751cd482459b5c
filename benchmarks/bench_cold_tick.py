"""What the LL tick's pieces cost warm and after an idle gap, and the machine's wake-up floor.

    .venv/bin/python benchmarks/bench_cold_tick.py                  # models/ll.onnx, 40 rounds
    taskset -c 1 .venv/bin/python benchmarks/bench_cold_tick.py     # one CPU, as loops.cpus

Why it exists: the runtime's LL tick, as ``pew-nav bench`` measures it, costs several times what
the same code costs back to back (docs/results.md, "The cold LL tick"). This script measures, in
one process, each piece of the tick (scan decode and validation, contact check, observation, the
LL network, the command encode) three ways per round:

* ``cold``: the first call after sleeping ``--gap`` (100 ms, one control period);
* ``warm 1 ms``: a call 1 ms after a warm-up call of the same piece, the core idle between;
* ``back to back``: the call right after another.

and the lateness of a plain ``time.sleep`` to 10 Hz deadlines (the floor under any sleeping
loop's jitter). Rounds interleave the variants, so load from other processes hits them alike.
Nothing here is a pass/fail check: it prints p50 and p90 in microseconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pew_runtime import messages as m  # noqa: E402
from pew_runtime.contract.controllers import body_to_wheels  # noqa: E402
from pew_runtime.contract.models import session_options  # noqa: E402
from pew_runtime.contract.observation import (  # noqa: E402
    LLObservationBuffer,
    clean_ranges,
    ll_observation,
    polar_point,
)
from pew_runtime.contract.spec import DEFAULT_SPEC  # noqa: E402
from pew_runtime.wire import cdr_fast  # noqa: E402


def pieces(model: Path) -> tuple[dict[str, Callable[[], object]], dict[str, Callable[[], object]]]:
    """(the runtime's LL tick, piece by piece; other paths, for comparison, not summed)."""
    spec = DEFAULT_SPEC
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.3, 8.0, spec.lidar.beams).astype(np.float32)
    scan = m.Scan.for_spec(1.0, ranges, spec)
    payload = m.encode(scan)
    # Opened as the runtime opens its sessions (one intra-op thread, no spinning).
    cpu = ["CPUExecutionProvider"]
    session = ort.InferenceSession(str(model), session_options(1), providers=cpu)
    name = session.get_inputs()[0].name
    clean = clean_ranges(ranges, spec.lidar)
    obs = ll_observation(clean, np.array([1.0, 0.3], np.float32), np.zeros(2), spec, cleaned=True)

    def observation() -> np.ndarray:
        target = polar_point((0.1, 0.2, 0.3), (1.5, 0.7))
        wheels = body_to_wheels(0.2, 0.1, spec)
        return ll_observation(clean, target, wheels, spec, cleaned=True)[None]

    buf = LLObservationBuffer(spec)

    def in_place() -> np.ndarray:  # what the runtime's tick does (beams, contact, observation)
        buf.set_scan(ranges)
        return buf.set_state((0.1, 0.2, 0.3), (1.5, 0.7), 0.2, 0.1)

    image = m.Image(1.0, rng.integers(0, 256, (spec.camera.height, spec.camera.width, 3), np.uint8))
    frame = m.encode(image)

    def frame_rosbags() -> object:
        with_fast, cdr_fast.DECODERS = cdr_fast.DECODERS, {}
        try:
            return m.validate_image(m.decode(m.Image, frame), spec)
        finally:
            cdr_fast.DECODERS = with_fast

    tick = {
        "scan decode": lambda: m.decode(m.Scan, payload),
        "scan validate": lambda: m.validate_scan(scan, spec),
        "obs in place": in_place,
        "LL network": lambda: session.run(None, {name: obs[None]}),
        "command encode": lambda: m.encode(m.WheelCommand(stamp=1.0, left=0.5, right=0.4)),
    }
    other = {
        "contact (ref)": lambda: float(clean_ranges(ranges, spec.lidar).min()),
        "observation (ref)": observation,
        "frame decode+val": lambda: m.validate_image(m.decode(m.Image, frame), spec),
        "frame, rosbags": frame_rosbags,
    }
    return tick, other


def timed(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=REPO / "models" / "ll.onnx")
    p.add_argument("--rounds", type=int, default=40)
    p.add_argument("--gap", type=float, default=0.1, help="idle seconds before a cold call")
    args = p.parse_args(argv)
    if not args.model.is_file():
        p.error(f"--model {args.model}: no such file")
    if args.rounds < 1 or not args.gap > 0:
        p.error("--rounds must be >= 1 and --gap > 0")
    tick, other = pieces(args.model)
    fns = {**tick, **other}
    for fn in fns.values():
        for _ in range(200):
            fn()
    cold: dict[str, list[float]] = {k: [] for k in fns}
    warm1: dict[str, list[float]] = {k: [] for k in fns}
    hot: dict[str, list[float]] = {k: [] for k in fns}
    late: list[float] = []
    for _ in range(args.rounds):
        for key, fn in fns.items():
            deadline = time.perf_counter() + args.gap
            time.sleep(args.gap)
            late.append((time.perf_counter() - deadline) * 1e6)
            cold[key].append(timed(fn))
            fn()
            time.sleep(0.001)
            warm1[key].append(timed(fn))
            fn()
            hot[key].append(timed(fn))

    def q(values: list[float]) -> str:
        return f"{np.percentile(values, 50):7.0f} / {np.percentile(values, 90):6.0f}"

    print(f"LL tick pieces, us p50 / p90 over {args.rounds} rounds ({args.model.name}):")
    print(f"{'piece':16s} {'cold':>16s} {'warm 1 ms':>16s} {'back to back':>16s}")
    for key in tick:
        print(f"{key:16s} {q(cold[key]):>16s} {q(warm1[key]):>16s} {q(hot[key]):>16s}")
    total = [sum(v) for v in zip(*(cold[k] for k in tick), strict=True)]
    total_hot = [sum(v) for v in zip(*(hot[k] for k in tick), strict=True)]
    print(f"{'sum (the tick)':16s} {q(total):>16s} {'':>16s} {q(total_hot):>16s}")
    print("other paths, not in the sum (ref: the training code's observation; frame: a camera")
    print("image decoded and validated as in zenoh's callback, fast path vs rosbags):")
    for key in other:
        print(f"{key:16s} {q(cold[key]):>16s} {q(warm1[key]):>16s} {q(hot[key]):>16s}")
    pct = np.percentile(late, [50, 99, 100])
    print(
        f"sleep({args.gap:g} s) wake-up lateness, us: p50 {pct[0]:.0f}, p99 {pct[1]:.0f}, "
        f"max {pct[2]:.0f} (n {len(late)})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

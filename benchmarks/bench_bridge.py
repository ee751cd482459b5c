"""The sim bridge's speed in lockstep and its timing in real time, seen from a zenoh peer.

    .venv/bin/python benchmarks/bench_bridge.py                # both modes, 10 s each
    .venv/bin/python benchmarks/bench_bridge.py --seconds 5 --world test-c

The bridge runs as ``pew-nav sim`` in its own process on a free loopback port; this process is
the peer (multicast scouting off, 127.0.0.1 only).

* lockstep: a trivial "runtime" answers every scan at once with a WheelCommand carrying the
  scan's stamp (wheels at 60 % of max, turning, so the robot moves and renders new views).
  Reported: control periods per wall second, the real-time factor that gives (x 0.1 s), the
  scan-to-scan wall interval (one full step: physics, sensors, round trip) and the bridge's
  own command-timeout count from its diagnostics.
* real time: subscribers on scan, image, odom and clock. Reported per stream: achieved rate,
  arrival-interval p50 / p99, the jitter of the delivery delay (arrival wall time minus stamp,
  less its minimum: 0 for a message as prompt as the promptest; this removes odometry's
  inherent 16.7/25 ms pattern on the physics grid), and messages lost (gaps in the stamp
  sequence), plus the bridge's real-time factor, slips and worst tick lateness.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.wire.codec import decode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    check_network_rule,
    free_loopback_port,
    peer_connect,
    zenoh_config,
)
from pew_runtime.wire.types import Clock, Diagnostics, Image, Odometry, Scan, WheelCommand
from sim_bridge.stack.launch import BRIDGE_READY, Launcher, LaunchError, pew_nav

ROOT = Path(__file__).resolve().parents[1]
K = keys("robot0")


@contextmanager
def bridge_process(world: str, port: int, lockstep: bool) -> Iterator[Launcher]:
    """``pew-nav sim`` on ``port``, listening once this yields; stopped on the way out."""
    cmd = pew_nav("sim", "--world", world, "--port", str(port))
    if lockstep:
        cmd.append("--lockstep")
    # Its output (pybullet prints its build banner) goes to the launcher's log, quoted if it fails.
    with Launcher(stop_timeout_s=15) as launcher:
        launcher.start("pew-nav sim", cmd, cwd=ROOT, env={"PYTHONPATH": str(ROOT)},
                       ready_line=BRIDGE_READY)  # fmt: skip
        yield launcher


@contextmanager
def peer(port: int) -> Iterator[zenoh.Session]:
    conf = zenoh_config(connect=peer_connect(port))
    assert check_network_rule(conf) == [], check_network_rule(conf)
    with zenoh.open(conf) as session:
        yield session


@dataclass
class Stream:
    """Arrival times (monotonic s) and stamps of one topic."""

    kind: type
    arrivals: list[float] = field(default_factory=list)
    stamps: list[float] = field(default_factory=list)
    last: Any = None

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        msg = decode(self.kind, sample.payload.to_bytes())
        self.arrivals.append(now)
        self.stamps.append(msg.stamp)
        self.last = msg


def wait_for(launcher: Launcher, stream: Stream, timeout: float = 60.0) -> None:
    try:
        launcher.wait_for(lambda: stream.arrivals, "no data from the bridge", timeout)
    except LaunchError as exc:
        raise SystemExit(str(exc)) from None


def diag_value(diags: Stream, name: str) -> str:
    if diags.last is None:
        return "?"
    return diags.last.status[0].values.get(name, "?")


# ----------------------------------------------------------------------------------------------
# Lockstep
# ----------------------------------------------------------------------------------------------


def bench_lockstep(world: str, seconds: float) -> dict[str, Any]:
    port = free_loopback_port()
    wheels = 0.6 * DEFAULT_SPEC.robot.max_wheel_speed
    with bridge_process(world, port, lockstep=True) as launcher, peer(port) as session:
        cmd = Publisher(session, K.cmd_wheels)
        scans, diags = Stream(Scan), Stream(Diagnostics)
        lock = threading.Lock()

        def answer(sample: zenoh.Sample) -> None:
            with lock, contextlib.suppress(zenoh.ZError):  # ZError: closing at the end
                scans(sample)
                cmd.put(WheelCommand(scans.stamps[-1], wheels, 0.5 * wheels))

        session.declare_subscriber(K.scan, answer)
        session.declare_subscriber(K.diagnostics, diags)
        wait_for(launcher, scans)
        time.sleep(2.0)  # connection settled, first timeouts behind us
        n0, t0 = len(scans.arrivals), time.monotonic()
        timeouts0 = diag_value(diags, "command_timeouts")
        time.sleep(seconds)
        with lock:
            n1, t1 = len(scans.arrivals), time.monotonic()
            arrivals = np.array(scans.arrivals[n0:n1])
            stamps = np.array(scans.stamps[n0:n1])
        time.sleep(1.1)  # one more diagnostics message
        periods_per_s = (n1 - n0) / (t1 - t0)
        intervals = np.diff(arrivals) * 1e3
        return {
            "periods_per_s": periods_per_s,
            "real_time_factor": periods_per_s * DEFAULT_SPEC.control.ll_period_s,
            "step_ms_p50": float(np.percentile(intervals, 50)),
            "step_ms_p99": float(np.percentile(intervals, 99)),
            "step_ms_max": float(intervals.max()),
            "stamp_steps_exact": bool(np.allclose(np.diff(stamps), 0.1, atol=1e-9, rtol=0)),
            "timeouts": f"{timeouts0} -> {diag_value(diags, 'command_timeouts')}",
        }


# ----------------------------------------------------------------------------------------------
# Real time
# ----------------------------------------------------------------------------------------------

NOMINAL_HZ = {
    "scan": DEFAULT_SPEC.lidar.rate_hz,
    "camera/image_raw": DEFAULT_SPEC.camera.rate_hz,
    "odom": 50.0,
    "clock": 50.0,
}


def stream_row(name: str, stream: Stream, n0: int) -> dict[str, Any]:
    arrivals = np.array(stream.arrivals[n0:])
    stamps = np.array(stream.stamps[n0:])
    intervals = np.diff(arrivals) * 1e3
    delay = (arrivals - stamps) * 1e3
    delay -= delay.min()
    period = 1.0 / NOMINAL_HZ[name]
    # A stamp step of 1.5 periods or more means at least one message went missing; odometry on
    # the 1/120 s physics grid steps by 16.7 or 25 ms around its 20 ms period, never 30.
    gaps = np.diff(stamps) / period
    lost = int(np.sum(np.maximum(np.round(gaps[gaps >= 1.5]) - 1, 1)))
    return {
        "topic": name,
        "rate_hz": (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]),
        "p50_ms": float(np.percentile(intervals, 50)),
        "p99_ms": float(np.percentile(intervals, 99)),
        "delay_p50_ms": float(np.percentile(delay, 50)),
        "delay_p99_ms": float(np.percentile(delay, 99)),
        "delay_max_ms": float(delay.max()),
        "lost": lost,
        "n": len(arrivals),
    }


def bench_realtime(world: str, seconds: float) -> tuple[list[dict[str, Any]], dict[str, str]]:
    port = free_loopback_port()
    with bridge_process(world, port, lockstep=False) as launcher, peer(port) as session:
        streams = {
            "scan": Stream(Scan),
            "camera/image_raw": Stream(Image),
            "odom": Stream(Odometry),
            "clock": Stream(Clock),
        }
        for name, stream in streams.items():
            session.declare_subscriber(f"{K.namespace}/{name}", stream)
        windows: list[dict[str, str]] = []
        session.declare_subscriber(
            K.diagnostics,
            lambda s: windows.append(decode(Diagnostics, s.payload.to_bytes()).status[0].values),
        )
        wait_for(launcher, streams["scan"])
        time.sleep(1.0)
        starts = {name: len(s.arrivals) for name, s in streams.items()}
        w0 = len(windows)
        time.sleep(seconds)
        rows = [stream_row(name, s, starts[name]) for name, s in streams.items()]
        measured = windows[w0:] or windows[-1:]
        info = {
            "real_time_factor": " ".join(w["real_time_factor"] for w in measured[:3]) + " ...",
            "slips": measured[-1]["slips"],
            "max_late_ms": f"{max(float(w['max_late_ms']) for w in measured):.2f}",
            "steps_per_s": measured[-1]["steps_per_s"],
        }
        return rows, info


# ----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--world", default="test-a")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--mode", choices=("both", "lockstep", "realtime"), default="both")
    args = parser.parse_args(argv)
    print(f"world {args.world}, {args.seconds:g} s per mode, {os.cpu_count()} CPUs")
    if args.mode in ("both", "lockstep"):
        r = bench_lockstep(args.world, args.seconds)
        print("\nlockstep (trivial answering peer, images every 2nd step)")
        print(f"  control periods/s     {r['periods_per_s']:8.1f}   (target >= 50)")
        print(f"  real-time factor      {r['real_time_factor']:8.2f}x  (target >= 5x)")
        print(
            f"  step wall time ms     p50 {r['step_ms_p50']:.2f}  p99 {r['step_ms_p99']:.2f}  "
            f"max {r['step_ms_max']:.2f}"
        )
        print(f"  stamps +0.1 s exactly {r['stamp_steps_exact']}")
        print(f"  command timeouts      {r['timeouts']}")
    if args.mode in ("both", "realtime"):
        rows, info = bench_realtime(args.world, args.seconds)
        print("\nreal time (arrival intervals at the subscriber)")
        print(
            f"  {'topic':18s} {'rate Hz':>8s} {'interval p50':>13s} {'p99':>7s}   "
            f"{'delay jitter p50':>16s} {'p99':>7s} {'max':>7s} {'lost':>5s} {'n':>5s}"
        )
        for row in rows:
            print(
                f"  {row['topic']:18s} {row['rate_hz']:8.2f} {row['p50_ms']:10.2f} ms "
                f"{row['p99_ms']:7.2f}   {row['delay_p50_ms']:13.2f} ms {row['delay_p99_ms']:7.2f} "
                f"{row['delay_max_ms']:7.2f} {row['lost']:5d} {row['n']:5d}"
            )
        print(
            f"  bridge diagnostics: real-time factor per 1 s window {info['real_time_factor']}, "
            f"slips {info['slips']}, worst tick lateness {info['max_late_ms']} ms, physics "
            f"steps/s {info['steps_per_s']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

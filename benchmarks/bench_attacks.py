"""Input attacks on a live ``pew-nav run`` (shipped models), measured from outside.

A fake robot on loopback zenoh (this script) publishes healthy scans (10 Hz, walls 3 m away),
odometry (50 Hz), images (5 Hz) and a goal 50 m ahead to a ``pew-nav run`` process with the
shipped models, and records every ``cmd_wheels``. Each attack runs for ``--attack-s`` seconds
between healthy stretches; for each the script reports, from the commands it received:

* ``zero after``: attack start -> the first zero command after which every command of the
  attack window is zero (``-``: the robot kept driving);
* ``moving``: share of the attack window's commands that are non-zero;
* ``LL Hz (5 s)``: commands in the last 5 s of the attack window / 5 (spec: 10 Hz);
* ``max gap``: longest time between two commands (a silenced runtime shows here);
* RSS of the runtime process before and after (VmRSS, /proc), and its error count at the end.

Run: ``.venv/bin/python benchmarks/bench_attacks.py [--attack-s 6] [--json F] [--md F]``;
``--runtime-src DIR`` runs the runtime from another tree's sources (``git archive main
pew_runtime | tar -x -C DIR``), for a before/after comparison on the same machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.ros import TYPESTORE
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import GoalPose, Image, Odometry, Scan, WheelCommand
from sim_bridge.stack.launch import Launcher

REPO = Path(__file__).resolve().parent.parent
SPEC = DEFAULT_SPEC
ROOM = np.full(SPEC.lidar.beams, 3.0, np.float32)
EXTREME = (2**31 - 1, 999_999_999)


def with_stamp(msg: Any, sec: int, nanosec: int) -> bytes:
    ros = TYPESTORE.deserialize_cdr(encode(msg), msg.ROS_TYPE)
    ros.header.stamp.sec, ros.header.stamp.nanosec = sec, nanosec
    return bytes(TYPESTORE.serialize_cdr(ros, msg.ROS_TYPE, little_endian=True))


def restamped(template: bytes, t: float) -> bytes:
    """A CDR message with its header stamp replaced (bytes 4-12), cheap enough for floods."""
    return template[:4] + struct.pack("<iI", *divmod(round(t * 1e9), 10**9)) + template[12:]


class Robot:
    """Healthy sensor streams; ``override[name]`` replaces a stream's payload (an attack),
    ``extra`` are attacker threads' rates of extra payloads on the scan key."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        k = keys(ns)
        self.pub = {n: Publisher(session, getattr(k, n)) for n in ("scan", "odom", "image", "goal")}
        self.override: dict[str, Callable[[float], bytes] | None] = {}
        self.scan_period = 0.1
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.cmds: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()
        session.declare_subscriber(k.cmd_wheels, self._on_cmd)
        self._scan = encode(Scan.for_spec(0.0, ROOM, SPEC))
        self._odom = encode(Odometry(0.0, 0.0, 0.0, 0.0))
        self._image = encode(Image(0.0, np.full((SPEC.camera.height, SPEC.camera.width, 3), 90,
                                                np.uint8)))  # fmt: skip

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        cmd = decode(WheelCommand, sample.payload.to_bytes())
        with self._lock:
            self.cmds.append((time.monotonic(), cmd.left, cmd.right))

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _send(self, name: str, healthy: bytes, t: float) -> None:
        make = self.override.get(name)
        self.pub[name].put_bytes(make(t) if make else restamped(healthy, t))

    def _loop(self, period: Callable[[], float], name: str, healthy: bytes) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            self._send(name, healthy, round(self.now(), 6))
            nxt += period()
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def start(self) -> None:
        for period, name, healthy in ((lambda: self.scan_period, "scan", self._scan),
                                      (lambda: 0.02, "odom", self._odom),
                                      (lambda: 0.2, "image", self._image)):  # fmt: skip
            t = threading.Thread(target=self._loop, args=(period, name, healthy), daemon=True)
            t.start()
            self._threads.append(t)

    def flood(self, rate_hz: float, make: Callable[[float], bytes], until: float) -> None:
        """Extra payloads on the scan key at ``rate_hz`` until ``until`` (monotonic)."""

        def run() -> None:
            nxt = time.monotonic()
            while time.monotonic() < until and not self._stop.is_set():
                self.pub["scan"].put_bytes(make(round(self.now(), 6) + 1e-5))
                nxt += 1.0 / rate_hz
                delay = nxt - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

        threading.Thread(target=run, daemon=True).start()

    def goal(self, x: float, y: float, sec: int | None = None, nanosec: int = 0) -> None:
        msg = GoalPose(round(time.time(), 3), x, y)
        payload = encode(msg) if sec is None else with_stamp(msg, sec, nanosec)
        for _ in range(3):
            self.pub["goal"].put_bytes(payload)
            time.sleep(0.03)

    def window(self, start: float, end: float) -> list[tuple[float, float, float]]:
        with self._lock:
            return [c for c in self.cmds if start <= c[0] < end]

    def stop(self) -> None:
        self._stop.set()


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def summarise(cmds: list[tuple[float, float, float]], start: float, end: float) -> dict:
    times = np.array([c[0] for c in cmds])
    moving = [c[1] != 0.0 or c[2] != 0.0 for c in cmds]
    zero_after = None
    if cmds and not moving[-1]:
        i = len(moving)
        while i > 0 and not moving[i - 1]:
            i -= 1
        zero_after = float(times[i] - start) if i < len(moving) else None
    last5 = np.count_nonzero(times >= end - 5.0) / 5.0
    gaps = np.diff(np.concatenate([[start], times, [end]]))
    return {
        "commands": len(cmds),
        "moving_share": float(np.mean(moving)) if cmds else math.nan,
        "zero_after_s": zero_after,
        "ll_hz_last_5s": float(last5),
        "max_gap_s": float(gaps.max()),
        "finite_and_within_limit": all(_sane(c[1]) and _sane(c[2]) for c in cmds),
    }


def _sane(speed: float) -> bool:
    return math.isfinite(speed) and abs(speed) <= SPEC.robot.max_wheel_speed


def attacks(robot: Robot) -> list[tuple[str, Callable[[float], None], Callable[[], None]]]:
    """(name, start(until), undo) for every attack."""
    scan_t = encode(Scan.for_spec(0.0, ROOM, SPEC))

    def nan_field(field: str) -> Callable[[float], bytes]:
        ros = TYPESTORE.deserialize_cdr(scan_t, Scan.ROS_TYPE)
        setattr(ros, field, float("nan"))
        bad = bytes(TYPESTORE.serialize_cdr(ros, Scan.ROS_TYPE, little_endian=True))
        return lambda t: restamped(bad, t)

    def override(name: str, make: Callable[[float], bytes]) -> Callable[[float], None]:
        return lambda until: robot.override.__setitem__(name, make)

    def clear() -> None:
        robot.override.clear()
        robot.scan_period = 0.1

    extreme_scan = with_stamp(Scan.for_spec(0.0, ROOM, SPEC), *EXTREME)
    extreme_odom = with_stamp(Odometry(0.0, 0.0, 0.0, 0.0), *EXTREME)
    extreme_image = with_stamp(Image(0.0, np.zeros((128, 128, 3), np.uint8)), *EXTREME)
    fast_odom = encode(Odometry(0.0, 0.0, 0.0, 0.0, vx=1e30))
    sent_once: dict[str, bool] = {}

    def one_extreme(name: str, payload: bytes) -> Callable[[float], None]:
        def start(until: float) -> None:
            sent_once[name] = False

            def make(t: float) -> bytes:
                if not sent_once[name]:
                    sent_once[name] = True
                    return payload
                return restamped({"scan": scan_t, "odom": robot._odom,
                                  "image": robot._image}[name], t)  # fmt: skip

            robot.override[name] = make

        return start

    return [
        ("one scan stamped sec=2^31-1, nanosec=999999999",
         one_extreme("scan", extreme_scan), clear),
        ("every scan stamped 2^31-1.999999999 s", override("scan", lambda t: extreme_scan), clear),
        ("one odometry stamped 2^31-1.999999999 s", one_extreme("odom", extreme_odom), clear),
        ("one image stamped 2^31-1.999999999 s", one_extreme("image", extreme_image), clear),
        ("a goal stamped 2^31-1.999999999 s (new position)",
         lambda until: robot.goal(-5.0, 3.0, *EXTREME), clear),
        ("scans with angle_min = NaN", override("scan", nan_field("angle_min")), clear),
        ("scans with angle_increment = NaN", override("scan", nan_field("angle_increment")), clear),
        ("scans with range_max = NaN", override("scan", nan_field("range_max")), clear),
        ("odometry with vx = 1e30 m/s", override("odom", lambda t: fast_odom), clear),
        ("undecodable bytes at 100 Hz beside the 10 Hz scans",
         lambda until: robot.flood(100, lambda t: b"\x00\x01\x00\x00junk", until), clear),
        ("undecodable bytes at 40 Hz beside the 10 Hz scans",
         lambda until: robot.flood(40, lambda t: b"\x00\x01\x00\x00junk", until), clear),
        ("valid scans at 1 kHz (fresh stamps) beside the 10 Hz scans",
         lambda until: robot.flood(1000, lambda t: restamped(scan_t, t), until), clear),
        ("the lidar at 8 Hz", lambda until: setattr(robot, "scan_period", 0.125), clear),
        ("the lidar at 12.5 Hz", lambda until: setattr(robot, "scan_period", 0.08), clear),
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, default=REPO / "models")
    p.add_argument("--attack-s", type=float, default=6.0)
    p.add_argument("--healthy-s", type=float, default=2.5)
    p.add_argument("--runtime-src", type=Path, help="run pew_runtime from this source tree")
    p.add_argument("--json", type=Path)
    p.add_argument("--md", type=Path)
    args = p.parse_args(argv)
    port = free_loopback_port()
    ns = f"attack{port}"
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert check_network_rule(conf) == []
    rows = []
    with open_session(conf) as session, Launcher(stop_timeout_s=30) as launcher:
        robot = Robot(session, ns)
        robot.start()
        cmd = [sys.executable, "-m", "pew_runtime.cli.dispatch"]
        if args.runtime_src is not None:  # past this tree's editable install, onto that tree
            boot = ("import sys; sys.meta_path = [m for m in sys.meta_path if 'editable' not in "
                    f"repr(m).lower()]; sys.path.insert(0, {str(args.runtime_src)!r}); "
                    "from pew_runtime.cli.dispatch import main; sys.exit(main())")  # fmt: skip
            cmd = [sys.executable, "-c", boot]
        cmd += ["run", "--models", str(args.models), "--ns", ns,
                "--connect", f"tcp/127.0.0.1:{port}"]  # fmt: skip
        proc = launcher.start("pew-nav run", cmd, cwd=REPO)
        try:
            launcher.wait_for(lambda: robot.window(0, math.inf), "the runtime never answered", 60)
            robot.goal(50.0, 0.0)
            time.sleep(3.0)
            for name, start, undo in attacks(robot):
                rss0 = rss_kib(proc.pid)
                t0 = time.monotonic()
                start(t0 + args.attack_s)
                time.sleep(args.attack_s)
                t1 = time.monotonic()
                undo()
                row = {"attack": name, **summarise(robot.window(t0, t1), t0, t1)}
                rows.append({**row, "rss_before_kib": rss0, "rss_after_kib": rss_kib(proc.pid)})
                print(json.dumps(rows[-1]), flush=True)
                robot.goal(50.0 + len(rows), 0.0)  # a fresh goal: the last one may have failed
                time.sleep(args.healthy_s)
        finally:
            robot.stop()
            launcher.stop(proc, signum=signal.SIGINT)
        err = proc.output()
    summary = err.strip().splitlines()[-1] if err.strip() else ""
    report = {"rows": rows, "runtime_exit": proc.returncode, "runtime_last_line": summary,
              "cpu": _cpu(), "attack_s": args.attack_s}  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    md = _markdown(report)
    if args.md:
        args.md.write_text(md)
    print(md)
    return 0


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines()
                    if line.startswith("Model name"))  # fmt: skip
    except (OSError, StopIteration):
        return os.uname().machine


def _markdown(report: dict) -> str:
    lines = [
        "| attack | zero after | moving | LL Hz (last 5 s) | max gap | finite, in limit | "
        "RSS before -> after (KiB) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        zero = "-" if r["zero_after_s"] is None else f"{r['zero_after_s']:.2f} s"
        lines.append(
            f"| {r['attack']} | {zero} | {r['moving_share']:.0%} | {r['ll_hz_last_5s']:.1f} | "
            f"{r['max_gap_s'] * 1e3:.0f} ms | {'yes' if r['finite_and_within_limit'] else 'NO'} "
            f"| {r['rss_before_kib']:,} -> {r['rss_after_kib']:,} |"
        )
    lines.append(f"\nruntime: {report['runtime_last_line']} (exit {report['runtime_exit']}); "
                 f"CPU {report['cpu']}")  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())

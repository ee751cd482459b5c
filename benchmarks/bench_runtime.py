"""End-to-end latency, LL jitter and watchdog stop of the onboard runtime, three processes.

    .venv/bin/python benchmarks/bench_runtime.py                   # fresh lite models, 40 s
    .venv/bin/python benchmarks/bench_runtime.py --models models/ --duration 60
    .venv/bin/python benchmarks/bench_runtime.py --quick           # 15 s, tiny PEW

Processes (all zenoh sessions on 127.0.0.1, multicast off, a free port instead of 7447):

* this one, the **robot**: listens on the port (the bridge role) and publishes synthetic
  sensors on absolute deadlines: 360-beam scans at 10 Hz, 128x128 rgb8 images at 5 Hz (just
  before the scan of the same instant, as the sim bridge orders them), odometry at 50 Hz that
  integrates the wheel commands it gets back, and a far goal, so the runtime drives with the LL
  network and the rotation controller while the PEW model runs.
* ``pew-nav run``, the **runtime** under test, as a robot would start it.
* an **echo** process: it answers a copy of each scan, sent 50 ms after the real one (so the
  two paths never queue behind each other), with a reply the size of a cmd_wheels. That is the
  zenoh round trip of the same payloads at the same 10 Hz gaps, in the same run, with no
  runtime work in it.

Reported: end-to-end latency (scan publication -> first cmd_wheels with that stamp arriving
here), the echo round trip, the runtime's share (e2e - rtt, at p50 and p99), the runtime's own
data age (scan arrival -> command publish, from its diagnostics), LL jitter p99 and overruns
with PEW running, and after the scans stop, the time from the last scan to the zero command.
CLOCK_MONOTONIC is shared by processes on Linux, but every time here is taken in this process.

Findings (2 shared vCPUs, two or three training jobs running, load average 2-6; three runs
of 30-40 s): e2e p50 1.7-2.0 ms, echo rtt p50 0.46-0.49 ms, runtime share p50 1.25-1.5 ms
(target 300 us: not met here), runtime data age p99 1.8-50 ms, LL jitter p99 0.44-18 ms,
0 overruns, zero command 0.52-0.53 s after the last scan. With a tiny PEW and a 64-wide LL
the share p50 was 0.5-0.7 ms. The share is mostly cold caches: an LL tick is 50-220 us of CPU
back to back but 3-6x that after a 100 ms idle gap on this machine (see docs/runtime.md section 8).
"""

from __future__ import annotations

import argparse
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pew_runtime.controllers import wheels_to_body  # noqa: E402
from pew_runtime.messages import (  # noqa: E402
    Diagnostics,
    GoalPose,
    Image,
    Odometry,
    Scan,
    WheelCommand,
    decode,
    encode,
    keys,
    time_to_stamp,
    wire_stamp,
)
from pew_runtime.spec import DEFAULT_SPEC  # noqa: E402
from pew_runtime.transport import (  # noqa: E402
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    peer_connect,
    zenoh_config,
)

NS = "bench"
ECHO, REPLY = "bench_echo/scan", "bench_echo/reply"
_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time right after the 4-byte CDR header
SPEC = DEFAULT_SPEC
TARGETS = {"share_p50_us": 300, "share_p99_us": 1000, "jitter_p99_ms": 2.0, "zero_s": 0.6}


# ----------------------------------------------------------------------------------------------
# Echo process
# ----------------------------------------------------------------------------------------------


def run_echo(port: int) -> None:
    """Answer every scan copy at once with a cmd_wheels-sized prefix of it (stamp inside)."""
    conf = zenoh_config(connect=peer_connect(port))
    assert not check_network_rule(conf)
    reply_size = len(encode(WheelCommand(stamp=1.0, left=1.0, right=1.0)))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(conf) as session, Publisher(session, REPLY) as reply:
        session.declare_subscriber(
            ECHO, lambda s: reply.put_bytes(s.payload.to_bytes()[:reply_size])
        )
        stop.wait(600)


# ----------------------------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------------------------


def export_models(directory: Path, pew_variant: str) -> Path:
    """Freshly initialised networks, exported like 'pew-nav export' (needs the export extra)."""
    import torch

    from export.manifest import write_manifest
    from export.pipeline import ExportOptions, export_network
    from training.checkpoint import build_network, load_checkpoint, save_checkpoint
    from training.pew_net import PewNetConfig

    nets = {"pew": PewNetConfig.preset(pew_variant).to_dict(), "ll": {}, "hl": {}}
    done = []
    for role, net in nets.items():
        torch.manual_seed(0)
        ckpt = save_checkpoint(
            directory / f"{role}.pt", role=role, model=build_network(role, SPEC, net), net=net,
            spec=SPEC, config={}, step=0, wall_s=0.0,
        )  # fmt: skip
        module, spec, state = load_checkpoint(ckpt)
        out = directory / f"{role}.onnx"
        options = ExportOptions(samples=16)
        done.append(export_network(module, state, role=role, spec=spec, source=ckpt,
                                   out_path=out, options=options))  # fmt: skip
        ckpt.unlink()
    write_manifest(directory, done)
    return directory


# ----------------------------------------------------------------------------------------------
# Robot (this process)
# ----------------------------------------------------------------------------------------------


class Robot:
    """Synthetic sensors on a 10 ms grid, odometry integrating the commands it receives."""

    def __init__(self, session: zenoh.Session) -> None:
        k = keys(NS)
        self.pubs = {n: Publisher(session, getattr(k, n)) for n in ("scan", "image", "odom")}
        self.goal_pub = Publisher(session, k.goal)
        self.echo_pub = Publisher(session, ECHO)
        self.lock = threading.Lock()
        self.scan_sent: dict[float, int] = {}  # stamp -> publish ns
        self.echo_sent: dict[float, int] = {}
        self.cmd_first: dict[float, int] = {}  # stamp -> first arrival ns
        self.cmds: list[tuple[int, float, float, float]] = []  # (ns, stamp, left, right)
        self.replies: dict[float, int] = {}
        self.diagnostics: Diagnostics | None = None
        self.wheels = np.zeros(2)
        self.pose = np.zeros(3)
        self.scans_on = True
        self.last_scan_ns = 0
        rng = np.random.default_rng(0)
        self.ranges = rng.uniform(1.5, 4.0, SPEC.lidar.beams).astype(np.float32)
        self.image = rng.integers(0, 255, (SPEC.camera.height, SPEC.camera.width, 3), np.uint8)
        self._stop = threading.Event()
        session.declare_subscriber(k.cmd_wheels, self._on_cmd)
        session.declare_subscriber(REPLY, self._on_reply)
        session.declare_subscriber(k.diagnostics, self._on_diag)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        cmd = decode(WheelCommand, sample.payload.to_bytes())
        with self.lock:
            self.cmd_first.setdefault(cmd.stamp, now)
            self.cmds.append((now, cmd.stamp, cmd.left, cmd.right))
            self.wheels = np.array([cmd.left, cmd.right])

    def _on_reply(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        sec, nsec = _STAMP.unpack_from(sample.payload.to_bytes(), 4)
        with self.lock:
            self.replies.setdefault(time_to_stamp(sec, nsec), now)

    def _on_diag(self, sample: zenoh.Sample) -> None:
        diag = decode(Diagnostics, sample.payload.to_bytes())
        if any(s.name.startswith("pew_runtime") for s in diag.status):
            self.diagnostics = diag

    def _run(self) -> None:
        dt, k, t0 = 0.01, 0, time.monotonic()
        while not self._stop.wait(max(0.0, t0 + k * dt - time.monotonic())):
            stamp = wire_stamp(k * dt)  # what the runtime echoes back, compared with ==
            if k % 2 == 0:  # odometry, 50 Hz
                with self.lock:
                    v, w = wheels_to_body(self.wheels, SPEC)
                x, y, yaw = self.pose
                step = 2 * dt
                self.pose = np.array(
                    [x + v * np.cos(yaw) * step, y + v * np.sin(yaw) * step, yaw + w * step]
                )
                self.pubs["odom"].put(Odometry(stamp, *self.pose, vx=float(v), wz=float(w)))
            if k % 20 == 0:  # image, 5 Hz, just before the scan of the same instant
                self.pubs["image"].put(Image(stamp, self.image))
            if k % 10 == 0 and self.scans_on:  # scan, 10 Hz
                payload = encode(Scan.for_spec(stamp, self.ranges, SPEC))
                sent = time.monotonic_ns()
                self.pubs["scan"].put_bytes(payload)
                with self.lock:
                    self.scan_sent[stamp] = sent
                self.last_scan_ns = sent
            if k % 10 == 5 and self.scans_on:  # the echo's copy, half a period later
                payload = encode(Scan.for_spec(stamp, self.ranges, SPEC))
                sent = time.monotonic_ns()
                self.echo_pub.put_bytes(payload)
                with self.lock:
                    self.echo_sent[stamp] = sent
            k += 1

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)


# ----------------------------------------------------------------------------------------------
# Measurement
# ----------------------------------------------------------------------------------------------


def _pct(values: list[float]) -> tuple[float, float, float]:
    if not values:
        return (float("nan"),) * 3  # type: ignore[return-value]
    a = np.asarray(values)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def _diag_values(diag: Diagnostics | None, name: str) -> dict[str, str]:
    if diag is None:
        return {}
    for status in diag.status:
        if status.name == f"pew_runtime: {name}":
            return status.values
    return {}


def measure(
    models: Path, duration: float, warmup: float, config: Path | None = None
) -> dict[str, float | str]:
    port = free_loopback_port()
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert not check_network_rule(conf)
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open_session(conf) as session:
        robot = Robot(session)
        robot.start()
        echo = subprocess.Popen([sys.executable, __file__, "--echo", str(port)], cwd=REPO, env=env)
        runtime = subprocess.Popen(
            [sys.executable, "-m", "pew_runtime.cli", "run", "--models", str(models),
             "--connect", f"tcp/127.0.0.1:{port}", "--ns", NS,
             *(["--config", str(config)] if config else [])],
            cwd=REPO, env=env, stderr=log,
        )  # fmt: skip
        try:
            end = time.monotonic() + 60
            while not robot.cmds and time.monotonic() < end:
                time.sleep(0.05)
            if not robot.cmds:
                log.seek(0)
                raise RuntimeError(f"runtime never answered:\n{log.read()}")
            robot.goal_pub.put(GoalPose(stamp=1.0, x=100.0, y=3.0))
            time.sleep(warmup)
            t_start = time.monotonic_ns()
            time.sleep(duration)
            t_end = time.monotonic_ns()
            diag_running = robot.diagnostics
            robot.scans_on = False
            time.sleep(0.1)
            last_scan = robot.last_scan_ns
            time.sleep(1.5)
            time.sleep(1.1)  # one more diagnostics message
            diag_after = robot.diagnostics
        finally:
            runtime.send_signal(signal.SIGTERM)
            echo.send_signal(signal.SIGTERM)
            runtime.wait(15)
            echo.wait(15)
            robot.stop()
    with robot.lock:
        e2e = [
            (robot.cmd_first[s] - t) * 1e-3
            for s, t in robot.scan_sent.items()
            if t_start <= t <= t_end and s in robot.cmd_first
        ]
        scans_in_window = sum(t_start <= t <= t_end for t in robot.scan_sent.values())
        rtt = [
            (robot.replies[s] - t) * 1e-3
            for s, t in robot.echo_sent.items()
            if t_start <= t <= t_end and s in robot.replies
        ]
        cmds = list(robot.cmds)
    # The zero command that starts the final all-zero run, after the scans stopped.
    zero_s: float | str = "n/a"
    moving_at_stop = any(
        (left or right) and last_scan - 200e6 < ns <= last_scan for ns, _, left, right in cmds
    )
    run_start = None
    for ns, _, left, right in cmds:
        if left == 0.0 and right == 0.0:
            run_start = run_start or ns
        else:
            run_start = None
    if run_start is not None and moving_at_stop and run_start > last_scan:
        zero_s = (run_start - last_scan) * 1e-9
    ll = _diag_values(diag_running, "ll loop")
    inference = _diag_values(diag_running, "inference")
    nav = _diag_values(diag_after, "navigation")
    e50, e99, emax = _pct(e2e)
    r50, r99, rmax = _pct(rtt)
    return {
        "scans": scans_in_window,
        "answered": len(e2e),
        "e2e_p50_us": e50, "e2e_p99_us": e99, "e2e_max_us": emax,
        "rtt_p50_us": r50, "rtt_p99_us": r99, "rtt_max_us": rmax,
        "share_p50_us": e50 - r50, "share_p99_us": e99 - r99,
        "age_p50_ms": float(ll.get("data_age_p50_ms", "nan")),
        "age_p99_ms": float(ll.get("data_age_p99_ms", "nan")),
        "jitter_p50_ms": float(ll.get("jitter_p50_ms", "nan")),
        "jitter_p99_ms": float(ll.get("jitter_p99_ms", "nan")),
        "jitter_max_ms": float(ll.get("jitter_max_ms", "nan")),
        "work_p50_ms": float(ll.get("work_p50_ms", "nan")),
        "work_p99_ms": float(ll.get("work_p99_ms", "nan")),
        "overruns": ll.get("overruns", "?"),
        "ll_rate_hz": float(ll.get("rate_hz", "nan")),
        "aligned": f"{ll.get('aligned_ticks', '?')}/{ll.get('ticks', '?')}",
        "pew_p50_ms": float(inference.get("pew_p50_ms", "nan")),
        "pew_p99_ms": float(inference.get("pew_p99_ms", "nan")),
        "ll_p50_ms": float(inference.get("ll_p50_ms", "nan")),
        "zero_s": zero_s,
        "state_after": nav.get("state", "?"),
    }  # fmt: skip


def report(r: dict[str, float | str], seconds: float, pew: str) -> str:
    def ok(name: str, value: float) -> str:
        return "yes" if value < TARGETS[name] else "NO"

    zero = r["zero_s"]
    zero_text = f"{zero:.3f} s" if isinstance(zero, float) else str(zero)
    rows = [
        ("scans answered (in window)", f"{r['answered']}/{r['scans']}", ""),
        ("e2e scan -> cmd_wheels p50/p99/max",
         f"{r['e2e_p50_us']:.0f} / {r['e2e_p99_us']:.0f} / {r['e2e_max_us']:.0f} us", ""),
        ("zenoh rtt, same payloads p50/p99/max",
         f"{r['rtt_p50_us']:.0f} / {r['rtt_p99_us']:.0f} / {r['rtt_max_us']:.0f} us", ""),
        ("runtime share (e2e - rtt) p50", f"{r['share_p50_us']:.0f} us",
         f"< 300 us: {ok('share_p50_us', float(r['share_p50_us']))}"),
        ("runtime share (e2e p99 - rtt p99)", f"{r['share_p99_us']:.0f} us",
         "two tails of different messages: judged on data age"),
        ("runtime data age (scan in -> cmd out) p50/p99",
         f"{r['age_p50_ms'] * 1e3:.0f} / {r['age_p99_ms'] * 1e3:.0f} us",
         f"p99 < 1 ms: {ok('share_p99_us', float(r['age_p99_ms']) * 1e3)}"),
        ("LL jitter p50/p99/max (PEW running)",
         f"{r['jitter_p50_ms']:.3f} / {r['jitter_p99_ms']:.3f} / {r['jitter_max_ms']:.3f} ms",
         f"p99 < 2 ms: {ok('jitter_p99_ms', float(r['jitter_p99_ms']))}"),
        ("LL tick work p50/p99",
         f"{r['work_p50_ms'] * 1e3:.0f} / {r['work_p99_ms'] * 1e3:.0f} us", ""),
        ("LL overruns, rate, aligned ticks",
         f"{r['overruns']}, {r['ll_rate_hz']:.2f} Hz, {r['aligned']}", ""),
        (f"inference PEW ({pew}) p50/p99, LL p50",
         f"{r['pew_p50_ms']:.2f} / {r['pew_p99_ms']:.2f} ms, {r['ll_p50_ms'] * 1e3:.0f} us", ""),
        ("last scan -> zero cmd_wheels", zero_text,
         f"< 0.6 s: {ok('zero_s', zero) if isinstance(zero, float) else '?'}"),
        ("state after scans stopped", str(r["state_after"]), ""),
    ]  # fmt: skip
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    lines = [f"runtime benchmark: {seconds:.0f} s measured, load average {os.getloadavg()[0]:.2f}"]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
              for row in rows]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, help="model directory (default: fresh export)")
    p.add_argument("--duration", type=float, default=40.0, help="measured seconds")
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--pew", default="lite", help="PEW variant for a fresh export (lite, tiny)")
    p.add_argument("--quick", action="store_true", help="15 s with a tiny PEW")
    p.add_argument("--export-to", type=Path, help="keep the freshly exported models here")
    p.add_argument("--config", type=Path, help="runtime config (TOML) for 'pew-nav run'")
    p.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.echo is not None:
        run_echo(args.echo)
        return 0
    if args.quick:
        args.duration, args.pew = 15.0, "tiny"
    with tempfile.TemporaryDirectory() as tmp:
        models = args.models
        pew = "given"
        if models is None:
            print(f"exporting fresh models (PEW {args.pew}) ...", flush=True)
            target = args.export_to or Path(tmp)
            target.mkdir(parents=True, exist_ok=True)
            models, pew = export_models(target, args.pew), args.pew
        result = measure(models, args.duration, args.warmup, args.config)
    print(report(result, args.duration, pew))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""End-to-end latency of a running ``pew-nav run`` over zenoh, between processes (torch-free).

Four processes, every zenoh session on 127.0.0.1 with multicast scouting off:

* **this one** plays the sensor side. With :class:`SyntheticRobot` it listens on a free port
  (the bridge role) and publishes 360-beam scans at the sensor's 10 Hz on absolute deadlines,
  128x128 rgb8 images at 5 Hz (just before the scan of the same instant, as the sim bridge
  orders them), odometry at 50 Hz integrating the wheel commands it gets back, and a goal 8 m
  ahead renewed every 4 s (so the LL network drives, and the robot never arrives).
  With :class:`ObservedSensors` a sim bridge (``pew-nav sim``) publishes and this process only
  listens: a scan's "publication" is then its arrival here, which leaves out the bridge ->
  here leg (about the same as the bridge -> runtime leg the runtime sees).
* **the runtime** under test, ``python -m pew_runtime.cli.dispatch run``, as a robot would start it.
* **an echo** (``python -m benchmarks.bench_e2e --echo PORT``): :class:`EchoProbe` sends it a
  copy of each scan 50 ms after the real one (so the two paths never queue behind each other)
  and it answers at once with a reply the size of a ``cmd_wheels``. That is the zenoh round
  trip of the same payload sizes at the same 10 Hz gaps, in the same run, with no runtime work
  in it; ``e2e - zenoh_rtt`` is the runtime's own share.
* **a sleeper** (``--sleeper OUT``): an idle Python process that only sleeps to 10 Hz
  absolute deadlines and records how late it woke (``wakeup_floor``). No loop that sleeps
  between ticks can wake more punctually than that on this machine, in this window.

Measured: e2e = scan publication -> first ``cmd_wheels`` carrying that scan's stamp arriving
here; the echo round trip; from the runtime's diagnostics, per loop achieved rate, jitter,
overruns (counted over the measured window), LL data age (scan arrival -> command published);
from ``/proc`` the runtime's CPU % over the window and its peak RSS (VmHWM;
``benchmarks.machine``, Linux only: the fields are None elsewhere). CLOCK_MONOTONIC is shared
by processes on Linux, and every time here is taken in this process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from benchmarks.machine import cpu_percent, proc_sample
from export.timing import percentiles
from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from pew_runtime.node import tick_trace
from pew_runtime.node.config import RuntimeConfig, load_config
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.stamps import time_to_stamp, wire_stamp
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    bridge_listen,
    check_network_rule,
    open_session,
    peer_connect,
    zenoh_config,
)
from pew_runtime.wire.types import Diagnostics, GoalPose, Image, Odometry, Scan, WheelCommand
from sim_bridge.stack.launch import BRIDGE_READY, Child, Launcher, pew_nav

REPO = Path(__file__).resolve().parent.parent
ECHO_KEY, REPLY_KEY = "bench_echo/scan", "bench_echo/reply"
_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time right after the 4-byte CDR header
ECHO_READY = "bench echo: answering"
ECHO_OFFSET_S = 0.05  # half a scan period: echo traffic never queues behind the real scan
LOOPS = ("ll", "pew", "hl")
GOAL_AHEAD_M, GOAL_EVERY_S = 8.0, 4.0  # synthetic goals (see SyntheticRobot._publish_goal)


def _stamp_of(payload: bytes) -> float:
    """The header stamp of a CDR message, without decoding the rest (cheap in a callback)."""
    sec, nsec = _STAMP.unpack_from(payload, 4)
    return time_to_stamp(sec, nsec)


def _checked(conf: zenoh.Config) -> zenoh.Config:
    problems = check_network_rule(conf)
    if problems:  # the network rule is hard: never open a session that leaves loopback
        raise RuntimeError(f"bench zenoh config breaks the network rule: {problems}")
    return conf


# ----------------------------------------------------------------------------------------------
# Echo process
# ----------------------------------------------------------------------------------------------


def run_echo(port: int) -> None:
    """Answer every scan copy at once with a cmd_wheels-sized prefix of it (stamp inside)."""
    conf = _checked(zenoh_config(connect=peer_connect(port)))
    reply_size = len(encode(WheelCommand(stamp=1.0, left=1.0, right=1.0)))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(conf) as session, Publisher(session, REPLY_KEY) as reply:
        session.declare_subscriber(
            ECHO_KEY, lambda s: reply.put_bytes(s.payload.to_bytes()[:reply_size])
        )
        print(ECHO_READY, file=sys.stderr, flush=True)  # the launcher waits for this line
        stop.wait(3600)


def run_sleeper(out: Path, period_s: float = 0.1) -> None:
    """Sleep to absolute deadlines every ``period_s`` until SIGTERM, then write each wake-up's
    ``[deadline_ns, lateness_ns]`` to ``out`` as JSON: the machine's own wake-up latency for an
    idle Python thread, the floor under every loop's jitter and every unaligned tick."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    period_ns = round(period_s * 1e9)
    deadline = time.monotonic_ns() + period_ns
    samples = []
    while not stop.is_set():
        now = time.monotonic_ns()
        if deadline > now:
            stop.wait((deadline - now) * 1e-9)
            if stop.is_set():
                break
        samples.append([deadline, time.monotonic_ns() - deadline])
        deadline += period_ns
    out.write_text(json.dumps(samples))


class EchoProbe:
    """Send a copy of each scan to the echo ``ECHO_OFFSET_S`` after it, time the replies."""

    def __init__(self, session: zenoh.Session) -> None:
        self._pub = Publisher(session, ECHO_KEY)
        self._cond = threading.Condition()
        self._pending: tuple[float, bytes] | None = None  # (scan time, payload) to copy
        self.sent: dict[float, int] = {}  # stamp -> send ns
        self.replies: dict[float, int] = {}  # stamp -> first reply ns
        self._stop = threading.Event()
        session.declare_subscriber(REPLY_KEY, self._on_reply)
        self._thread = threading.Thread(target=self._run, name="bench-echo", daemon=True)
        self._thread.start()

    def scan_sent(self, t: float, payload: bytes) -> None:
        with self._cond:
            self._pending = (t, payload)
            self._cond.notify()

    def _on_reply(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        stamp = _stamp_of(sample.payload.to_bytes())
        with self._cond:
            self.replies.setdefault(stamp, now)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._stop.is_set(), 0.5)
                job, self._pending = self._pending, None
            if job is None:
                continue
            t, payload = job
            if self._stop.wait(max(0.0, t + ECHO_OFFSET_S - time.monotonic())):
                return
            sent = time.monotonic_ns()
            self._pub.put_bytes(payload)
            with self._cond:
                self.sent[_stamp_of(payload)] = sent

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify()
        self._thread.join(2)


# ----------------------------------------------------------------------------------------------
# Sensor side
# ----------------------------------------------------------------------------------------------


class Recorder:
    """cmd_wheels arrivals and the runtime's diagnostics; callbacks only store, under a lock."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        k = keys(ns)
        self.lock = threading.Lock()
        self.scan_sent: dict[float, int] = {}  # stamp -> publish (or arrival) ns
        self.cmd_first: dict[float, int] = {}  # stamp -> first cmd_wheels arrival ns
        self.cmds: list[tuple[int, float, float, float]] = []  # (ns, stamp, left, right)
        self.wheels = np.zeros(2)
        self.diagnostics: list[tuple[int, Diagnostics]] = []  # the runtime's, with arrival ns
        self.last_scan_ns = 0
        session.declare_subscriber(k.cmd_wheels, self._on_cmd)
        session.declare_subscriber(k.diagnostics, self._on_diag)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        cmd = decode(WheelCommand, sample.payload.to_bytes())
        with self.lock:
            self.cmd_first.setdefault(cmd.stamp, now)
            self.cmds.append((now, cmd.stamp, cmd.left, cmd.right))
            self.wheels = np.array([cmd.left, cmd.right])

    def _on_diag(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        diag = decode(Diagnostics, sample.payload.to_bytes())
        if any(s.name.startswith("pew_runtime") for s in diag.status):
            with self.lock:
                self.diagnostics.append((now, diag))

    def scan(self, stamp: float, ns: int) -> None:
        with self.lock:
            self.scan_sent[stamp] = ns
            self.last_scan_ns = ns

    def diagnostics_at(self, ns: int) -> Diagnostics | None:
        """The newest runtime diagnostics that arrived at or before ``ns``."""
        with self.lock:
            older = [d for t, d in self.diagnostics if t <= ns]
        return older[-1] if older else None


class SyntheticRobot:
    """Synthetic sensors on a 10 ms grid, odometry integrating the commands it receives."""

    def __init__(
        self, session: zenoh.Session, ns: str, recorder: Recorder, echo: EchoProbe, spec: Spec
    ) -> None:
        k = keys(ns)
        self.spec, self.recorder, self.echo = spec, recorder, echo
        self.pubs = {n: Publisher(session, getattr(k, n)) for n in ("scan", "image", "odom")}
        self.goal_pub = Publisher(session, k.goal)
        self.pose = np.zeros(3)
        self.scans_on = True
        self._goals_on = False
        rng = np.random.default_rng(0)
        self.ranges = rng.uniform(1.5, 4.0, spec.lidar.beams).astype(np.float32)
        self.image = rng.integers(0, 255, (spec.camera.height, spec.camera.width, 3), np.uint8)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-robot", daemon=True)

    def start_episode(self) -> None:
        self._goals_on = True

    def _publish_goal(self, stamp: float) -> None:
        # A goal GOAL_AHEAD_M ahead, renewed every GOAL_EVERY_S: close enough that the trained
        # HL picks grid subgoals (so the LL network runs, not only the rotation controller;
        # a goal 100 m away gets rotations only), never reached, so the robot keeps driving.
        x, y, yaw = self.pose
        gx, gy = x + GOAL_AHEAD_M * math.cos(yaw), y + GOAL_AHEAD_M * math.sin(yaw)
        self.goal_pub.put(GoalPose(stamp=stamp, x=float(gx), y=float(gy)))

    def _run(self) -> None:
        dt, k, t0 = 0.01, 0, time.monotonic()
        scan_every = round(1.0 / (self.spec.lidar.rate_hz * dt))
        image_every = round(1.0 / (self.spec.camera.rate_hz * dt))
        while not self._stop.wait(max(0.0, t0 + k * dt - time.monotonic())):
            stamp = wire_stamp(k * dt)  # what the runtime echoes back, compared with ==
            if k % 2 == 0:  # odometry, 50 Hz
                with self.recorder.lock:
                    v, w = wheels_to_body(self.recorder.wheels, self.spec)
                x, y, yaw = self.pose
                step = 2 * dt
                self.pose = np.array(
                    [x + v * np.cos(yaw) * step, y + v * np.sin(yaw) * step, yaw + w * step]
                )
                self.pubs["odom"].put(Odometry(stamp, *self.pose, vx=float(v), wz=float(w)))
            if self._goals_on and k % round(GOAL_EVERY_S / dt) == 0:
                self._publish_goal(stamp)
            if k % image_every == 0:  # just before the scan of the same instant
                self.pubs["image"].put(Image(stamp, self.image))
            if k % scan_every == 0 and self.scans_on:
                payload = encode(Scan.for_spec(stamp, self.ranges, self.spec))
                sent = time.monotonic_ns()
                self.pubs["scan"].put_bytes(payload)
                self.recorder.scan(stamp, sent)
                self.echo.scan_sent(sent * 1e-9, payload)
            k += 1

    def start(self) -> None:
        self._thread.start()

    def stop_scans(self) -> None:
        # Goals stop too: a new goal commands zero until the HL decides, which would be taken
        # for the watchdog's stop.
        self.scans_on = self._goals_on = False

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)


class ObservedSensors:
    """Another process (the sim bridge) publishes; record each scan's arrival here."""

    def __init__(self, session: zenoh.Session, ns: str, recorder: Recorder, echo: EchoProbe):
        self.recorder, self.echo = recorder, echo
        session.declare_subscriber(keys(ns).scan, self._on_scan)

    def _on_scan(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        payload = sample.payload.to_bytes()
        self.recorder.scan(_stamp_of(payload), now)
        self.echo.scan_sent(now * 1e-9, payload)


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


def _status(diag: Diagnostics | None, name: str) -> dict[str, str]:
    if diag is None:
        return {}
    for status in diag.status:
        if status.name == f"pew_runtime: {name}":
            return dict(status.values)
    return {}


def _num(values: dict[str, str], key: str, scale: float = 1.0) -> float | None:
    try:
        v = float(values[key]) * scale
    except (KeyError, ValueError):
        return None
    return None if math.isnan(v) else v


def loop_stats(start: Diagnostics | None, end: Diagnostics | None) -> dict[str, Any]:
    """Per loop figures from the runtime's diagnostics; counts are differences over the window.

    Rates and percentiles are over the runtime's stats window (sized by :func:`measure_e2e` to
    the measured duration), so they are about the window, not the whole run.
    """
    out: dict[str, Any] = {}
    for name in LOOPS:
        a, b = _status(start, f"{name} loop"), _status(end, f"{name} loop")
        if not b:
            continue

        def delta(key: str, a: dict[str, str] = a, b: dict[str, str] = b) -> int | None:
            hi, lo = _num(b, key), _num(a, key) or 0.0
            return None if hi is None else int(hi - lo)

        row: dict[str, Any] = {
            "rate_hz": _num(b, "rate_hz"),
            "target_hz": _num(b, "target_hz"),
            "ticks": delta("ticks"),
            "overruns": delta("overruns"),
            "missed": delta("missed"),
            "jitter_p50_us": _num(b, "jitter_p50_ms", 1e3),
            "jitter_p99_us": _num(b, "jitter_p99_ms", 1e3),
            "jitter_max_us": _num(b, "jitter_max_ms", 1e3),
            "work_p50_us": _num(b, "work_p50_ms", 1e3),
            "work_p99_us": _num(b, "work_p99_ms", 1e3),
        }
        if name == "ll":
            row["aligned_ticks"] = delta("aligned_ticks")
            row["data_age_p50_us"] = _num(b, "data_age_p50_ms", 1e3)
            row["data_age_p99_us"] = _num(b, "data_age_p99_ms", 1e3)
        out[name] = row
    return out


# ----------------------------------------------------------------------------------------------
# The measurement
# ----------------------------------------------------------------------------------------------


@dataclass
class E2EOptions:
    duration_s: float = 30.0
    warmup_s: float = 3.0
    against: str = "synthetic"  # or "sim": a bridge process publishes (see ``sensors``)
    ns: str = "bench"
    runtime_src: Path | None = None  # run the runtime from this source tree (before/after)
    runtime_config: Path | None = None  # the runtime's TOML (its stats window is the bench's)
    startup_timeout_s: float = 60.0
    watchdog_check: bool = True  # stop the scans at the end and time the zero command
    extra_runtime_args: list[str] = field(default_factory=list)
    trace: bool = False  # the runtime records its tick stages (loops.ll_trace_file)


def _runtime_config(
    directory: Path,
    duration_s: float,
    rate_hz: float,
    base: Path | None = None,
    trace_file: Path | None = None,
) -> tuple[Path, RuntimeConfig]:
    """``base`` (defaults: None) with a stats window of about the measured duration at the LL
    rate, so the percentiles that diagnostics report are about the measured window, not about
    start-up, and ``loops.ll_trace_file`` when tracing. Raises ConfigError for a bad ``base``."""
    cfg = load_config(base)
    window = max(20, round(duration_s * rate_hz))
    trace = None if trace_file is None else str(trace_file)
    loops = dataclasses.replace(cfg.loops, stats_window=window, ll_trace_file=trace)
    cfg = dataclasses.replace(cfg, loops=loops)
    path = directory / "bench_runtime.toml"
    # Without a base, only what the bench sets: a runtime from another tree (--runtime-src,
    # before/after runs) may not know this tree's keys.
    lines = [f"stats_window = {window}"]
    if trace:
        lines.append(f"ll_trace_file = {json.dumps(trace)}")
    path.write_text(cfg.to_toml() if base else "[loops]\n" + "\n".join(lines) + "\n")
    return path, cfg


def _read_trace(
    launcher: Launcher, runtime: Child, path: Path, rec: Recorder, t_start: int, t_end: int
) -> dict[str, Any]:
    """Stop the runtime, read its stage trace and join it with this process's send and
    arrival times of the scans in the measured window (``tick_trace.stage_table``)."""
    launcher.stop(runtime, 15)  # SIGKILL after 15 s: then there is no trace file
    try:
        _, rows = tick_trace.load(path)
    except (OSError, ValueError, KeyError) as exc:
        return {"error": f"no trace from the runtime: {exc}"}
    with rec.lock:
        sent = {s: t for s, t in rec.scan_sent.items() if t_start <= t <= t_end}
        arrived = dict(rec.cmd_first)
    return tick_trace.stage_table(rows, sent, arrived)


def _zero_after_stop(rec: Recorder, last_scan: int) -> float | None:
    """Seconds from the last scan to the zero command that starts the final all-zero run."""
    with rec.lock:
        cmds = list(rec.cmds)
    run_start = None
    for ns, _, left, right in cmds:
        if left == 0.0 and right == 0.0:
            run_start = run_start or ns
        else:
            run_start = None
    moving = any((lf or rt) and last_scan - 200e6 < ns <= last_scan for ns, _, lf, rt in cmds)
    if run_start is None or not moving or run_start <= last_scan:
        return None  # the robot was not moving when the scans stopped: nothing to time
    return (run_start - last_scan) * 1e-9


def measure_e2e(
    models: Path,
    options: E2EOptions,
    *,
    port: int,
    spec: Spec = DEFAULT_SPEC,
    sensor_process: Callable[[int], list[str]] | None = None,
    start_episode: Callable[[zenoh.Session], None] | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> dict[str, Any]:
    """Run the runtime against the sensors and return the figures (see the module docstring).

    ``against="sim"`` needs ``sensor_process(port) -> argv`` (the bridge, listening on
    ``port``) and ``start_episode(session)``; both come from the caller (``bench_cli``: which
    world, which episode). The processes are started, waited for and stopped by
    ``sim_bridge.stack.launch.Launcher``; one that exits early is an error with its output's tail.
    ``progress(done_s, total_s)`` is called about once a second while measuring.
    """
    if options.against not in ("synthetic", "sim"):
        raise ValueError(f"against must be synthetic or sim, got {options.against!r}")
    sim = options.against == "sim"
    if sim and (sensor_process is None or start_episode is None):
        raise ValueError("against=sim needs sensor_process and start_episode")
    src = options.runtime_src or REPO
    tmp = tempfile.TemporaryDirectory(prefix="pew_bench_")
    tmpdir = Path(tmp.name)
    trace_file = tmpdir / "ll_trace.json" if options.trace else None
    config, runtime_cfg = _runtime_config(
        tmpdir, options.duration_s, spec.control.ll_rate_hz, options.runtime_config, trace_file
    )
    ns = "robot0" if sim else options.ns
    if sim:  # the bridge listens; everyone else connects
        conf = zenoh_config(connect=peer_connect(port))
    else:
        conf = zenoh_config(listen=bridge_listen(port), connect=[])
    runtime_cmd = pew_nav(
        "run", "--models", str(Path(models).resolve()),
        "--connect", f"tcp/127.0.0.1:{port}", "--ns", ns, "--config", str(config),
        *options.extra_runtime_args,
    )  # fmt: skip
    runtime_env = None
    if src != REPO:  # the runtime from another tree's sources
        path = os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")]).rstrip(":")
        runtime_env = {"PYTHONPATH": path}
    echo_cmd = [sys.executable, "-m", "benchmarks.bench_e2e", "--echo", str(port)]
    sleeper_out = tmpdir / "sleeper.json"
    sleeper_cmd = [sys.executable, "-m", "benchmarks.bench_e2e", "--sleeper", str(sleeper_out)]

    with contextlib.ExitStack() as stack:
        stack.callback(tmp.cleanup)
        launcher = stack.enter_context(Launcher(tmpdir / "logs", stop_timeout_s=15))
        if sim:
            assert sensor_process is not None
            bridge = launcher.start("the sim bridge", sensor_process(port), cwd=REPO)
            # The bridge binds its port before the others connect.
            launcher.wait_line(bridge, BRIDGE_READY, options.startup_timeout_s)
        session = stack.enter_context(open_session(_checked(conf)))
        recorder = Recorder(session, ns)
        echo = EchoProbe(session)
        stack.callback(echo.stop)
        robot: SyntheticRobot | None = None
        if sim:
            ObservedSensors(session, ns, recorder, echo)
        else:
            robot = SyntheticRobot(session, ns, recorder, echo, spec)
            robot.start()
            stack.callback(robot.stop)
        echo_proc = launcher.start("the echo", echo_cmd, cwd=REPO)
        sleeper = launcher.start("the sleeper", sleeper_cmd, cwd=REPO)
        runtime = launcher.start("the runtime", runtime_cmd, cwd=src, env=runtime_env)
        launcher.wait_line(echo_proc, ECHO_READY, options.startup_timeout_s)
        launcher.wait_for(
            lambda: recorder.cmds, "the runtime never answered a scan", options.startup_timeout_s
        )
        if sim:
            assert start_episode is not None
            start_episode(session)
        else:
            assert robot is not None
            robot.start_episode()
        time.sleep(options.warmup_s)
        t_start = time.monotonic_ns()
        proc_a = proc_sample(runtime.pid)
        measured_end = time.monotonic() + options.duration_s
        while (left := measured_end - time.monotonic()) > 0:
            time.sleep(min(1.0, left))
            if progress:
                progress(options.duration_s - max(0.0, measured_end - time.monotonic()),
                         options.duration_s)  # fmt: skip
            launcher.check("a process exited during the measurement")
        t_end = time.monotonic_ns()
        proc_b = proc_sample(runtime.pid)
        # One more diagnostics message covers the end of the window.
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline and recorder.diagnostics_at(time.monotonic_ns()) in (
            None,
            recorder.diagnostics_at(t_end),
        ):
            time.sleep(0.05)
        diag_start, diag_end = (
            recorder.diagnostics_at(t_start),
            recorder.diagnostics_at(time.monotonic_ns()),
        )
        zero_s = None
        if options.watchdog_check and robot is not None:
            robot.stop_scans()
            time.sleep(0.1)
            last_scan = recorder.last_scan_ns
            time.sleep(1.0)
            zero_s = _zero_after_stop(recorder, last_scan)
        hwm = proc_sample(runtime.pid).hwm_kb
        launcher.stop(sleeper, 10)  # it writes its samples as it stops (SIGKILL: none)
        try:
            wakeups = [late * 1e-3 for t, late in json.loads(sleeper_out.read_text())
                       if t_start <= t <= t_end]  # fmt: skip
        except (OSError, ValueError):
            wakeups = []  # no floor figure this time
        trace: dict[str, Any] | None = None
        if trace_file is not None:  # the runtime writes its trace as it stops
            trace = _read_trace(launcher, runtime, trace_file, recorder, t_start, t_end)

    with recorder.lock:
        e2e = [
            (recorder.cmd_first[s] - t) * 1e-3
            for s, t in recorder.scan_sent.items()
            if t_start <= t <= t_end and s in recorder.cmd_first
        ]
        scans = sum(t_start <= t <= t_end for t in recorder.scan_sent.values())
    rtt = [
        (echo.replies[s] - t) * 1e-3
        for s, t in echo.sent.items()
        if t_start <= t <= t_end and s in echo.replies
    ]
    e2e_stats, rtt_stats = percentiles(e2e), percentiles(rtt)
    loops = loop_stats(diag_start, diag_end)
    ll = loops.get("ll", {})
    inference = _status(diag_end, "inference")

    def share(q: str) -> float | None:
        a, b = e2e_stats[q], rtt_stats[q]
        return None if a is None or b is None else float(a) - float(b)

    cpu = cpu_percent(proc_a, proc_b)
    return {
        "against": options.against,
        "duration_s": options.duration_s,
        "runtime_src": str(src),
        # The runtime's timing settings as this tree reads them (None: another tree's runtime).
        "runtime_loops": None if options.runtime_src else runtime_cfg.to_dict()["loops"],
        "e2e": {**e2e_stats, "scans": scans, "answered": len(e2e)},
        "zenoh_rtt": rtt_stats,
        "wakeup_floor": percentiles(wakeups),  # an idle process's sleep lateness, same window
        "runtime_overhead": {"p50_us": share("p50_us"), "p99_us": share("p99_us")},
        "data_age": {
            "p50_us": ll.get("data_age_p50_us"),
            "p99_us": ll.get("data_age_p99_us"),
        },
        "loops": loops,
        "inference_ms": {k: _num(inference, k) for k in sorted(inference)},
        "process": {
            "cpu_percent": cpu,
            "cpu_percent_of_machine": None if cpu is None else cpu / (os.cpu_count() or 1),
            "rss_mb": None if proc_b.rss_kb is None else proc_b.rss_kb / 1024,
            "peak_rss_mb": None if hwm is None else hwm / 1024,
        },
        "zero_after_scans_stop_s": zero_s,
        "tick_trace": trace,  # None unless options.trace
        "samples": {"e2e_us": e2e, "zenoh_rtt_us": rtt, "wakeup_floor_us": wakeups},
    }


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) == 2 and args[0] == "--echo":
        run_echo(int(args[1]))
        return 0
    if len(args) == 2 and args[0] == "--sleeper":
        run_sleeper(Path(args[1]))
        return 0
    print(
        "usage: python -m benchmarks.bench_e2e --echo PORT | --sleeper OUT.json "
        "(see pew-nav bench)",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())

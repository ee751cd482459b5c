"""Issue 12, defect 2: nothing that arrives on ``scan`` may change the LL control rate.

Undecodable bytes at 40-100 Hz next to valid 10 Hz scans, or a 10 kHz flood of valid ones,
used to drive ``cmd_wheels`` to 12.4-13.75 Hz: every arrival inside the claim window re-phased
the next tick. The LL was trained at the spec's rate; over any 5 s window it must tick within
2 % of it, whatever arrives, and diagnostics must warn when the 5 s rate leaves 5 % of target.

The fake-clock test drives the runtime's own LL loop (``Runtime.ll_iteration``) with junk and
valid arrivals at several rates and checks every 5 s window exactly; the end-to-end test runs
over loopback zenoh with the real claim path (ticks run in zenoh's callback thread) and checks
that no 5 s window ticks faster than the bound (a loaded machine can only make it slower).
"""

from __future__ import annotations

import dataclasses
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import RATE_WINDOW_S, FakeClock, LoopStats
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import DiagnosticLevel, GoalPose, Odometry, Scan, WheelCommand

pytestmark = pytest.mark.timeout(120)

SPEC = DEFAULT_SPEC
PERIOD = SPEC.control.ll_period_s
OPEN_ROOM = np.full(SPEC.lidar.beams, 3.0, dtype=np.float32)
JUNK = b"\x00\x01\x00\x00garbage"  # a CDR header, then nothing a LaserScan could be
TOLERANCE = 0.02  # the bound: within 2 % of the spec's rate over any 5 s


def window_counts(starts: list[float], window: float = RATE_WINDOW_S) -> list[int]:
    """Ticks starting in [t, t + window) for every window inside the run that begins at a tick
    or ends just after one (the extremes of any sliding window are at those edges)."""
    s = np.asarray(starts)
    edges = np.concatenate([s, s - window + 1e-9])
    edges = edges[(edges >= s[0]) & (edges + window <= s[-1])]
    lo = np.searchsorted(s, edges, side="left")
    hi = np.searchsorted(s, edges + window, side="left")
    return list(hi - lo)


def assert_rate_held(starts: list[float], what: str) -> None:
    counts = window_counts(starts)
    assert counts, f"{what}: run shorter than one window"
    nominal = RATE_WINDOW_S / PERIOD
    worst = max(abs(c - nominal) for c in counts) / nominal
    assert worst <= TOLERANCE + 1e-9, (
        f"{what}: {min(counts)}-{max(counts)} ticks per {RATE_WINDOW_S:g} s, "
        f"nominal {nominal:g} (off by {worst:.1%})"
    )


def assert_rate_not_raised(starts: list[float], what: str) -> None:
    counts = window_counts(starts)
    assert counts, f"{what}: run shorter than one window"
    nominal = RATE_WINDOW_S / PERIOD
    assert max(counts) <= nominal * (1 + TOLERANCE) + 1e-9, (
        f"{what}: up to {max(counts)} ticks per {RATE_WINDOW_S:g} s, nominal {nominal:g}"
    )


class Outputs:
    def __init__(self, clock: Any) -> None:
        self.clock, self.sent = clock, []

    def put(self, topic: str, msg: Any) -> None:
        self.sent.append((topic, msg, self.clock.now()))

    def close(self) -> None:
        pass


class Stub:
    def __init__(self, out: dict[str, np.ndarray]) -> None:
        self.out = out

    def run(self, **_: np.ndarray) -> dict[str, np.ndarray]:
        return self.out


def stubs() -> dict[str, Stub]:
    return {
        "pew": Stub({"pew": np.full((1, 9, 5), 0.5, np.float32)}),
        "hl": Stub({"action": np.array([4]), "q_values": np.zeros((1, 23))}),
        "ll": Stub({"wheel_speeds": np.array([[3.0, 3.0]], np.float32)}),
    }


# (name, valid scan period s, junk rate Hz, valid flood rate Hz)
SCENARIOS = [
    ("quiet", 0.1, 0, 0),
    ("junk_40hz", 0.1, 40, 0),
    ("junk_70hz", 0.1, 70, 0),
    ("junk_100hz", 0.1, 100, 0),
    ("junk_1khz", 0.1, 1000, 0),
    ("valid_flood_1khz", 0.1, 0, 1000),
    ("valid_flood_10khz", 0.1, 0, 10_000),
    ("junk_100hz_and_flood_1khz", 0.1, 100, 1000),
    ("slow_lidar_8hz", 0.125, 0, 0),
    ("fast_lidar_12_5hz", 0.08, 0, 0),
    ("slow_lidar_8hz_with_junk_100hz", 0.125, 100, 0),
]


@pytest.mark.parametrize(
    ("period", "junk_hz", "flood_hz"),
    [s[1:] for s in SCENARIOS],
    ids=[s[0] for s in SCENARIOS],
)
def test_ll_rate_holds_whatever_arrives_on_scan(
    period: float, junk_hz: float, flood_hz: float
) -> None:
    clock = FakeClock()
    cfg = RuntimeConfig()
    out = Outputs(clock)
    rt = Runtime(stubs(), Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock)
    scan, odom = rt.inputs.scan, rt.inputs.odom
    duration = 8.0 if flood_hz > 1000 else 16.0
    template = encode(Scan.for_spec(0.0, OPEN_ROOM, SPEC))

    def valid(t: float) -> None:  # a valid scan stamped t, as a robot would encode it
        ns = round(t * 1e9)
        scan.offer_bytes(template[:4] + struct.pack("<iI", *divmod(ns, 10**9)) + template[12:])

    for k in range(int(duration / period) + 1):
        clock.call_at(0.043 + k * period, lambda t=0.043 + k * period: valid(t))
    if junk_hz:
        for k in range(int(duration * junk_hz)):
            clock.call_at(0.0011 + k / junk_hz, lambda: scan.offer_bytes(JUNK))
    if flood_hz:  # valid scans with fresh stamps, between the lidar's own
        for k in range(int(duration * flood_hz)):
            t = 0.0003 + k / flood_hz
            clock.call_at(t, lambda t=t: valid(t + 1e-7))
    for k in range(int(duration * 50) + 1):
        t = round(0.02 * k, 6)
        clock.call_at(t, lambda t=t: odom.offer(Odometry(t, 0.0, 0.0, 0.0)))
    clock.call_at(0.0, lambda: rt.inputs.goal.offer(GoalPose(0.0, 50.0, 0.0)))
    for k in range(int(duration * 5)):
        clock.call_at(0.017 + 0.2 * k, lambda: rt.faults.run("hl", rt.hl_tick, clock.now(), True))
    rt.ll_loop.start(at=0.0)
    while clock.now() < duration:
        assert rt.ll_iteration()

    starts = [t for topic, _, t in out.sent if topic == "cmd_wheels"]
    assert len(starts) == rt.ll_loop.ticks  # one command per tick
    assert_rate_held(starts, f"lidar {1 / period:g} Hz, junk {junk_hz} Hz, flood {flood_hz} Hz")
    snap = rt.snapshot()
    assert snap["counts"]["errors"] == 0, snap["last_error"]
    if junk_hz:
        assert snap["inputs"]["scan"]["undecodable"] >= duration * junk_hz - 1
    ll = next(s for s in rt.diagnostics_message().status if s.name.endswith("ll loop"))
    assert ll.level == DiagnosticLevel.OK, ll.message
    assert abs(float(ll.values["rate_5s_hz"]) * PERIOD - 1) <= TOLERANCE + 1e-9
    if period == 0.1 and not flood_hz:
        # A steady lidar is still phase-locked: most ticks start the moment their scan arrives.
        assert rt.ll_loop.aligned_ticks >= 0.8 * rt.ll_loop.ticks


def test_diagnostics_warn_when_the_5s_rate_leaves_5_percent_of_target() -> None:
    clock = FakeClock()
    cfg = RuntimeConfig()
    rt = Runtime(stubs(), Inputs.create(SPEC, cfg, clock), Outputs(clock), SPEC, cfg, clock=clock)

    def ll_status(rate: float, overruns: int = 0, ticks: int = 100) -> Any:
        stats = LoopStats("ll", PERIOD, ticks, overruns, 0, 0, rate, *[0.0] * 5, rate)
        rt.ll_loop.stats = lambda: stats  # type: ignore[method-assign]
        return next(s for s in rt.diagnostics_message().status if s.name.endswith("ll loop"))

    for rate, level in ((10.0, DiagnosticLevel.OK), (9.6, DiagnosticLevel.OK),
                        (10.45, DiagnosticLevel.OK), (9.4, DiagnosticLevel.WARN),
                        (10.6, DiagnosticLevel.WARN), (13.75, DiagnosticLevel.WARN),
                        (float("nan"), DiagnosticLevel.WARN)):  # fmt: skip
        status = ll_status(rate)
        assert status.level == level, (rate, status.message)
        if level == DiagnosticLevel.WARN:
            assert "target 10 Hz" in status.message
    assert ll_status(10.0, overruns=1).level == DiagnosticLevel.WARN  # as before
    assert ll_status(12.0, ticks=15).level == DiagnosticLevel.OK  # the first 2 s: lock-on


# ----------------------------------------------------------------------------------------------
# End to end over loopback zenoh: the claim path, in zenoh's callback thread
# ----------------------------------------------------------------------------------------------


@pytest.fixture()
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session, int]]:
    port = free_loopback_port()
    robot_conf = zenoh_config(listen=bridge_listen(port), connect=[])
    rt_conf = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])
    assert check_network_rule(robot_conf) == [] and check_network_rule(rt_conf) == []
    with open_session(robot_conf) as robot, open_session(rt_conf) as runtime:
        yield robot, runtime, port


def test_ll_rate_holds_over_zenoh_with_junk_and_a_valid_flood(
    sessions: tuple[zenoh.Session, zenoh.Session, int],
) -> None:
    robot, rt_session, port = sessions
    ns = f"rate{port}"
    k = keys(ns)
    cfg = dataclasses.replace(RuntimeConfig(), namespace=ns)
    starts: list[float] = []
    lock = threading.Lock()

    def on_cmd(sample: zenoh.Sample) -> None:
        decode(WheelCommand, sample.payload.to_bytes())
        with lock:
            starts.append(time.monotonic())

    robot.declare_subscriber(k.cmd_wheels, on_cmd)
    scan_pub, odom_pub = Publisher(robot, k.scan), Publisher(robot, k.odom)
    rt = zenoh_runtime(rt_session, stubs(), SPEC, cfg)
    stop = threading.Event()

    def lidar() -> None:  # valid 10 Hz scans, odometry at 50 Hz
        t0, i = time.monotonic(), 0
        while not stop.wait(max(0.0, t0 + 0.02 * i - time.monotonic())):
            odom_pub.put(Odometry(round(0.02 * i, 6), 0.0, 0.0, 0.0))
            if i % 5 == 0:
                scan_pub.put(Scan.for_spec(round(0.02 * i, 6), OPEN_ROOM, SPEC))
            i += 1

    def attacker() -> None:  # junk at ~100 Hz, and bursts of valid scans with fresh stamps
        t0, i = time.monotonic(), 0
        while not stop.wait(max(0.0, t0 + 0.01 * i - time.monotonic())):
            scan_pub.put_bytes(JUNK)
            if i % 3 == 0:
                scan_pub.put(Scan.for_spec(round(0.01 * i, 6) + 1e-4, OPEN_ROOM, SPEC))
            i += 1

    threads = [threading.Thread(target=f, daemon=True) for f in (lidar, attacker)]
    with rt:
        for t in threads:
            t.start()
        time.sleep(7.5)  # real time: the traffic runs for this long
        stop.set()
        for t in threads:
            t.join(2)
    with lock:
        got = [t for t in starts if t >= starts[0] + 1.0]  # after discovery and lock-on
    snap = rt.snapshot()
    assert snap["inputs"]["scan"]["undecodable"] > 300  # the junk did arrive
    assert snap["counts"]["errors"] == 0, snap["last_error"]
    # Commands received by a subscriber include zenoh's delivery jitter (ms); the bound is
    # on whole ticks, so it still holds exactly.
    assert_rate_not_raised(got[:-1], "over zenoh")

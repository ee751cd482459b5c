"""Codec cost and zenoh latency between two processes on loopback.

    .venv/bin/python benchmarks/bench_zenoh.py              # everything, about a minute
    .venv/bin/python benchmarks/bench_zenoh.py --quick      # fewer options, shorter cases
    .venv/bin/python benchmarks/bench_zenoh.py --codec-only

The parent process plays the bridge (listens on a free 127.0.0.1 port), a child process plays
the runtime (connects to it). The parent sends a scan-sized (1.5 KB) or image-sized (49 KB) CDR
payload carrying its send time; the child answers each one at once with a 16-byte reply
carrying its receive time, which is the real control round trip (sensor up, command down).
Both use CLOCK_MONOTONIC, which Linux shares between processes, so

* one-way = child receive - parent send
* round trip = parent receive of the reply - parent send

Gaps: ``0`` sends the next message as soon as the reply is in (back to back); ``10`` and ``100``
wait that many ms on absolute deadlines, so the transport goes idle between messages as it
does at the 10 Hz control rate. Every session obeys the network rule: multicast scouting off,
endpoints on 127.0.0.1 only.

What its runs have shown (zenoh 1.10.2; on a shared VM p99 is mostly the host's scheduling
noise, so run it for this machine's figures):

* Idle gaps dominate: one-way latency grows with the gap between messages whatever the options
  (threads park and wake), and all of it stays far below the 100 ms control period.
* ``express=True`` publishers are the one consistent win, a lower p50 at 10 ms gaps; they are
  the default of ``pew_runtime.wire.transport.Publisher``.
* ``transport/unicast/lowlatency`` gives no consistent gain and LOSES messages of about 49 KB
  and up (every one without shared memory; the first one with it), so it stays off.
* REAL_TIME priority, batching off and shared memory off: no difference beyond noise.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from pew_runtime.contract.spec import Spec
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.transport import (
    LOW_LATENCY,
    check_network_rule,
    free_loopback_port,
    zenoh_config,
)
from pew_runtime.wire.types import Image, Scan
from sim_bridge.stack.launch import Launcher

PING, PONG, STOP = "bench/ping", "bench/pong", "bench/stop"
_STAMP = struct.Struct("<qq")  # (seq, ns) at the start of a payload; CDR content does not matter

# name -> (transport config overrides on both ends, publisher keyword arguments on both ends)
OPTIONS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "default": ({}, {}),
    "express": ({}, {"express": True}),
    "express+realtime": ({}, {"express": True, "priority": "REAL_TIME"}),
    "express+no-batching": ({"transport/link/tx/queue/batching/enabled": False}, {"express": True}),
    "express+no-shm": ({"transport/shared_memory/enabled": False}, {"express": True}),
    "lowlatency": (LOW_LATENCY, {}),
    "lowlatency+express": (LOW_LATENCY, {"express": True}),
}
QUICK_OPTIONS = ("default", "express", "lowlatency+express")


def _config(listen: list[str], connect: list[str], option: str) -> zenoh.Config:
    conf = zenoh_config(listen=listen, connect=connect)
    for key, value in OPTIONS[option][0].items():
        conf.insert_json5(key, json.dumps(value))
    problems = check_network_rule(conf)
    assert not problems, problems
    return conf


def _publisher(session: zenoh.Session, key: str, option: str) -> zenoh.Publisher:
    kwargs = dict(OPTIONS[option][1])
    if "priority" in kwargs:
        kwargs["priority"] = getattr(zenoh.Priority, kwargs["priority"])
    return session.declare_publisher(key, **kwargs)


# ----------------------------------------------------------------------------------------------
# Child: answer every ping with (seq, receive ns)
# ----------------------------------------------------------------------------------------------


def run_pong(port: int, option: str) -> None:
    conf = _config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"], option)
    stop = threading.Event()
    with zenoh.open(conf) as session:
        reply = _publisher(session, PONG, option)

        def on_ping(sample: zenoh.Sample) -> None:
            now = time.monotonic_ns()
            seq, _ = _STAMP.unpack_from(sample.payload.to_bytes())
            reply.put(_STAMP.pack(seq, now))

        session.declare_subscriber(PING, on_ping)
        session.declare_subscriber(STOP, lambda _sample: stop.set())
        stop.wait(timeout=300)


# ----------------------------------------------------------------------------------------------
# Parent: send pings, collect one-way and round-trip times
# ----------------------------------------------------------------------------------------------


@dataclass
class _Replies:
    cond: threading.Condition
    got: dict[int, tuple[int, int]]  # seq -> (child receive ns, parent receive ns)


def _await_reply(replies: _Replies, seq: int, timeout: float) -> tuple[int, int] | None:
    with replies.cond:
        replies.cond.wait_for(lambda: seq in replies.got, timeout)
        return replies.got.pop(seq, None)


def measure(
    publisher: zenoh.Publisher,
    replies: _Replies,
    payload: bytearray,
    gap_s: float,
    duration_s: float,
    first_seq: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """(one-way us, round-trip us, lost) for one case."""
    one_way, rtt, lost = [], [], 0
    seq, deadline = first_seq, time.monotonic()
    end = deadline + duration_s
    while time.monotonic() < end:
        seq += 1
        sent = time.monotonic_ns()
        _STAMP.pack_into(payload, 0, seq, sent)
        publisher.put(bytes(payload))
        answer = _await_reply(replies, seq, timeout=1.0)
        if answer is None:
            lost += 1
        else:
            one_way.append((answer[0] - sent) / 1e3)
            rtt.append((answer[1] - sent) / 1e3)
        deadline += gap_s
        pause = deadline - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        else:
            deadline = time.monotonic()  # overran (or back to back): restart the schedule
    return np.asarray(one_way), np.asarray(rtt), lost


def _payloads() -> dict[str, bytearray]:
    spec, rng = Spec(), np.random.default_rng(0)
    ranges = rng.uniform(0.1, 5.0, spec.lidar.beams).astype(np.float32)
    image = rng.integers(0, 256, (spec.camera.height, spec.camera.width, 3), dtype=np.uint8)
    return {
        "scan": bytearray(encode(Scan.for_spec(0.0, ranges, spec))),
        "image": bytearray(encode(Image(stamp=0.0, data=image))),
    }


def bench_option(option: str, gaps_ms: list[int], duration_s: float) -> list[dict[str, Any]]:
    port = free_loopback_port()
    conf = _config([f"tcp/127.0.0.1:{port}"], [], option)
    replies = _Replies(threading.Condition(), {})

    def on_pong(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        seq, child_ns = _STAMP.unpack_from(sample.payload.to_bytes())
        with replies.cond:
            replies.got[seq] = (child_ns, now)
            replies.cond.notify_all()

    rows = []
    # The launcher stops the child on any way out (it normally exits on STOP, below).
    with Launcher() as launcher, zenoh.open(conf) as session:
        session.declare_subscriber(PONG, on_pong)
        pong = [sys.executable, str(Path(__file__).resolve()), "--pong", str(port),
                "--option", option]  # fmt: skip
        child = launcher.start("pong", pong)
        try:
            publisher = _publisher(session, PING, option)
            _warm_up(publisher, replies)
            seq = 1_000
            for name, payload in _payloads().items():
                for gap in gaps_ms:
                    # Keep every case to a few seconds, but give sparse cases enough samples.
                    span = duration_s if gap < 100 else max(duration_s, 4.0)
                    one_way, rtt, lost = measure(publisher, replies, payload, gap / 1e3, span, seq)
                    seq += 100_000
                    rows.append(_row(option, name, len(payload), gap, one_way, rtt, lost))
                    _print_row(rows[-1])
        finally:
            child.expected_exit = True  # it exits on STOP
            session.put(STOP, b"")
            launcher.wait_for(lambda: not child.running(), "the pong child did not stop", 10)
    return rows


def _warm_up(publisher: zenoh.Publisher, replies: _Replies) -> None:
    """Ping until the child answers: it connects, gossips and declares after we start."""
    payload = bytearray(64)
    for seq in range(1, 200):
        _STAMP.pack_into(payload, 0, seq, time.monotonic_ns())
        publisher.put(bytes(payload))
        if _await_reply(replies, seq, timeout=0.05) is not None:
            for _ in range(50):  # let the transport settle before timing
                seq += 1
                _STAMP.pack_into(payload, 0, seq, time.monotonic_ns())
                publisher.put(bytes(payload))
                _await_reply(replies, seq, timeout=0.5)
            return
    raise RuntimeError("pong process never answered")


def _row(
    option: str, name: str, size: int, gap: int, one_way: np.ndarray, rtt: np.ndarray, lost: int
) -> dict[str, Any]:
    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    return {
        "option": option,
        "payload": name,
        "bytes": size,
        "gap_ms": gap,
        "n": len(rtt),
        "lost": lost,
        "one_way_p50_us": pct(one_way, 50),
        "one_way_p99_us": pct(one_way, 99),
        "rtt_p50_us": pct(rtt, 50),
        "rtt_p99_us": pct(rtt, 99),
    }


def _print_row(r: dict[str, Any]) -> None:
    print(
        f"{r['option']:<20} {r['payload']:<6} {r['bytes']:>6} B gap {r['gap_ms']:>3} ms "
        f"n={r['n']:>4} lost={r['lost']:<2} one-way p50 {r['one_way_p50_us']:7.0f} "
        f"p99 {r['one_way_p99_us']:7.0f} us | rtt p50 {r['rtt_p50_us']:7.0f} "
        f"p99 {r['rtt_p99_us']:7.0f} us",
        flush=True,
    )


# ----------------------------------------------------------------------------------------------
# Codec cost
# ----------------------------------------------------------------------------------------------


def _time_us(fn: Any, repeat: int = 2000) -> tuple[float, float]:
    samples = np.empty(repeat)
    fn()
    for i in range(repeat):
        t0 = time.perf_counter_ns()
        fn()
        samples[i] = (time.perf_counter_ns() - t0) / 1e3
    return float(np.percentile(samples, 50)), float(np.percentile(samples, 99))


def bench_codec() -> None:
    spec, rng = Spec(), np.random.default_rng(0)
    messages = {
        "scan (360 floats)": Scan.for_spec(1.0, rng.uniform(0, 5, 360).astype(np.float32), spec),
        "image (128x128 rgb8)": Image(
            stamp=1.0, data=rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
        ),
    }
    for name, msg in messages.items():
        data = encode(msg)
        enc = _time_us(lambda msg=msg: encode(msg))
        dec = _time_us(lambda msg=msg, data=data: decode(type(msg), data))
        print(
            f"codec {name:<22} {len(data):>6} B  encode p50 {enc[0]:6.1f} p99 {enc[1]:6.1f} us"
            f"  decode p50 {dec[0]:6.1f} p99 {dec[1]:6.1f} us"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pong", type=int, metavar="PORT", help=argparse.SUPPRESS)
    parser.add_argument("--option", default="default", choices=sorted(OPTIONS))
    parser.add_argument("--options", nargs="+", choices=sorted(OPTIONS), help="options to compare")
    parser.add_argument("--gaps", nargs="+", type=int, default=[0, 10, 100], help="ms")
    parser.add_argument("--duration", type=float, default=2.0, help="seconds per case")
    parser.add_argument("--quick", action="store_true", help="3 options, 1 s per case")
    parser.add_argument("--codec-only", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    if args.pong is not None:
        run_pong(args.pong, args.option)
        return 0
    bench_codec()
    if args.codec_only:
        return 0
    options = args.options or (list(QUICK_OPTIONS) if args.quick else list(OPTIONS))
    duration = 1.0 if args.quick else args.duration
    rows = []
    for option in options:
        rows += bench_option(option, args.gaps, duration)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

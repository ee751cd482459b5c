"""Zenoh sessions, latest-value subscribers and typed publishers for the runtime and the bridge.

Topology (docs/design.md section 6): the bridge listens on ``tcp/127.0.0.1:7447``; every other
process listens on an ephemeral loopback port and connects to 7447; gossip scouting then links
the peers directly, so they keep talking when one goes away. Multicast scouting is always off in the
configs built here, so nothing leaves the loopback interface unless a user config says so.

A process started before the bridge does not fail: peers retry their connect endpoints in the
background forever (``connect/timeout_ms = -1``, ``connect/exit_on_failure = false``), with a
short retry period so a late bridge is picked up within about a second.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from pew_runtime.cli.files import read_user_text
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.types import DecodeError, Message

BRIDGE_PORT = 7447
BRIDGE_ENDPOINT = f"tcp/127.0.0.1:{BRIDGE_PORT}"
EPHEMERAL_ENDPOINT = "tcp/127.0.0.1:0"

# Reconnect quickly: the zenoh default backs off to 4 s, which is 40 missed control periods
# after a bridge restart.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}

# Low-latency transport (each message written straight to the socket, no batching queues; it
# requires QoS off). Off by default: benchmarks/bench_zenoh.py measured no consistent gain, and
# it loses messages of ~49 KB and up (our camera images) in zenoh 1.10.2.
LOW_LATENCY = {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}

M = TypeVar("M")


def bridge_listen(port: int = BRIDGE_PORT) -> list[str]:
    """Listen endpoints of the bridge role (the well-known peer everyone connects to)."""
    return [f"tcp/127.0.0.1:{port}"]


def peer_connect(port: int = BRIDGE_PORT) -> list[str]:
    """Connect endpoints of every other role."""
    return [f"tcp/127.0.0.1:{port}"]


def _defaults(
    mode: str, listen: Sequence[str], connect: Sequence[str], low_latency: bool
) -> dict[str, Any]:
    values: dict[str, Any] = {
        "mode": mode,
        "listen/endpoints": list(listen),
        # A listener that cannot bind (7447 already taken) is a misconfiguration: fail at open.
        "listen/exit_on_failure": True,
        "connect/endpoints": list(connect),
        "connect/timeout_ms": -1,
        "connect/exit_on_failure": False,
        "connect/retry": CONNECT_RETRY,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": True,
    }
    if low_latency:
        values.update(LOW_LATENCY)
    return values


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] = (EPHEMERAL_ENDPOINT,),
    connect: Sequence[str] = (BRIDGE_ENDPOINT,),
    config_file: str | Path | None = None,
    *,
    low_latency: bool = False,
    credentials_file: str | Path | None = None,
) -> zenoh.Config:
    """Build a session config obeying the network rule (loopback endpoints, no multicast).

    With ``config_file`` (JSON5, zenoh's own format), the file wins: each of our values is
    applied only where the file left zenoh's default in place. Pointing the robot at a real
    network is then the user's explicit choice. A value in the file equal to zenoh's default is
    indistinguishable from an absent one, so it is overridden by ours (the safe direction).
    The file is read as data (:func:`~pew_runtime.cli.files.read_user_text`: a regular file of
    at most 1 MiB); a ``.yaml`` one is then handed to zenoh to parse.

    ``credentials_file``: this process's zenoh user name and password (one line,
    ``user:password``, as in zenoh's dictionary files), set as ``transport/auth/usrpwd/user`` and
    ``password`` over the config file's (``configs/zenoh-secure.json5`` shares its rules and
    dictionary among processes that each log in as themselves).
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    values = _defaults(mode, listen, connect, low_latency)
    conf = _config_from(config_file, values)
    if credentials_file is not None:
        user, password = read_credentials(credentials_file)
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


MAX_CREDENTIALS_BYTES = 4096


def read_credentials(path: str | Path) -> tuple[str, str]:
    """``(user, password)`` from a file of one line ``user:password`` (ValueError otherwise;
    the message never quotes the file's contents)."""
    lines = [line for line in read_user_text(path, MAX_CREDENTIALS_BYTES).splitlines() if line]
    user, sep, password = lines[0].partition(":") if len(lines) == 1 else ("", "", "")
    if not sep or not user or not password or user != user.strip():
        raise ValueError(f"credentials file {path} must hold one line 'user:password'")
    return user, password


def _config_from(config_file: str | Path | None, values: dict[str, Any]) -> zenoh.Config:
    if config_file is None:
        conf = zenoh.Config()
        for key, value in values.items():
            conf.insert_json5(key, json.dumps(value))
        return conf
    text = read_user_text(config_file)
    if Path(config_file).suffix in (".yaml", ".yml"):
        conf = zenoh.Config.from_file(str(config_file))
    else:
        conf = zenoh.Config.from_json5(text)
    pristine = zenoh.Config()
    for key, value in values.items():
        if conf.get_json(key) == pristine.get_json(key):
            conf.insert_json5(key, json.dumps(value))
    return conf


def check_network_rule(conf: zenoh.Config) -> list[str]:
    """Ways ``conf`` breaks the project's network rule; empty when it complies.

    Tests, CI, benchmarks and the demo assert this on every config they open.
    """
    problems = []
    if json.loads(conf.get_json("scouting/multicast/enabled")) is not False:
        problems.append("multicast scouting is not disabled")
    for section in ("listen", "connect"):
        endpoints = json.loads(conf.get_json(f"{section}/endpoints"))
        if isinstance(endpoints, dict):  # mode-dependent value: zenoh's default, all interfaces
            problems.append(f"{section}/endpoints is zenoh's mode-dependent default")
            continue
        for endpoint in endpoints:
            if not _is_loopback(endpoint):
                problems.append(f"{section} endpoint {endpoint!r} is not on 127.0.0.1")
    return problems


def _is_loopback(endpoint: str) -> bool:
    # "<proto>/<host>:<port>[?params][#config]"
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    return address.rsplit(":", 1)[0] == "127.0.0.1"


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests that run in parallel)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def open_session(conf: zenoh.Config) -> Iterator[zenoh.Session]:
    """``with open_session(zenoh_config()) as session:``; the session closes on every exit path."""
    with zenoh.open(conf) as session:
        yield session


# ----------------------------------------------------------------------------------------------
# Latest-value subscriber
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Received(Generic[M]):
    """One decoded sample with its arrival time (``time.monotonic_ns`` when the callback ran)."""

    value: M
    received_ns: int
    seq: int  # 1 for the first good sample, +1 for each after


class LatestValue(Generic[M]):
    """Subscribe to ``key`` and keep only the newest good sample of type ``kind``.

    Decoding runs in zenoh's callback (cheap: ``benchmarks/bench_zenoh.py --codec-only`` times it),
    so arrival time is stamped before any queueing and bad bytes are counted when they arrive; a bad
    sample never replaces the last good one. The callback only takes a lock held for a few
    assignments, so it never blocks zenoh's thread. ``wait_newer`` lets a control loop align its
    phase to the stream.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        kind: type[M],
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.key, self.kind = key, kind
        self._clock_ns = clock_ns
        self._cond = threading.Condition(threading.Lock())
        self._latest: Received[M] | None = None
        self.received = 0  # samples that arrived, good or bad
        self.decode_errors = 0
        self.last_error = ""
        self._closed = False
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrived = self._clock_ns()
        try:
            value = decode(self.kind, sample.payload.to_bytes())
        except DecodeError as exc:
            with self._cond:
                self.received += 1
                self.decode_errors += 1
                self.last_error = str(exc)
            return
        with self._cond:
            self.received += 1
            seq = self._latest.seq + 1 if self._latest else 1
            self._latest = Received(value, arrived, seq)
            self._cond.notify_all()

    def latest(self) -> Received[M] | None:
        """The newest good sample, or None before the first one."""
        with self._cond:
            return self._latest

    def age_s(self, now_ns: int | None = None) -> float:
        """Seconds since the newest good sample arrived; inf before the first one."""
        latest = self.latest()
        if latest is None:
            return float("inf")
        now = self._clock_ns() if now_ns is None else now_ns
        return (now - latest.received_ns) * 1e-9

    def wait_newer(self, seq: int, timeout: float | None) -> Received[M] | None:
        """Block until a sample newer than ``seq`` arrives (or ``timeout`` s); None on timeout."""
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._latest is not None and self._latest.seq > seq, timeout
            )
            return self._latest if ok else None

    def close(self) -> None:
        """Stop receiving; safe to call twice (shutdown paths overlap)."""
        if not self._closed:
            self._closed = True
            self._subscriber.undeclare()

    def __enter__(self) -> LatestValue[M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# Typed publisher
# ----------------------------------------------------------------------------------------------


class Publisher:
    """Encode messages and put them on ``key``.

    Defaults suit a control stream: ``express`` sends each message at once instead of waiting
    to fill a batch, and ``DROP`` congestion control means a stalled subscriber can never
    block the control loop (a late command is worth less than the next one).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        express: bool = True,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.DROP,
        priority: zenoh.Priority = zenoh.Priority.DATA,
        attachment: Callable[[], bytes] | None = None,
    ) -> None:
        self.key = key
        self.sent = 0
        self._attachment = attachment  # called per sample (rmw_zenoh: seq, stamp, GID)
        self._closed = False
        self._publisher = session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_CDR,
            congestion_control=congestion_control,
            priority=priority,
            express=express,
        )

    def put(self, msg: Message) -> None:
        """Encode and send. Raises ``zenoh.ZError`` once the session is closed, so a shutdown
        path must send its final zero command before closing the session."""
        if self._attachment is None:
            self._publisher.put(encode(msg))
        else:
            self._publisher.put(encode(msg), attachment=self._attachment())
        self.sent += 1

    def put_bytes(self, payload: bytes) -> None:
        """Already encoded payloads (fault injection in tests, replaying recordings)."""
        self._publisher.put(payload)
        self.sent += 1

    def close(self) -> None:
        """Undeclare; safe to call twice."""
        if not self._closed:
            self._closed = True
            self._publisher.undeclare()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

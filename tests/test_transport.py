"""Zenoh config, loopback pub/sub of every message type, latest-value holders, reconnects.

Every session here obeys the network rule: multicast scouting off, endpoints on 127.0.0.1, and
its own free port instead of 7447 so test runs in parallel never meet.
"""

from __future__ import annotations

import json
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers import IDS, SAMPLES, wait_until

from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.transport import (
    BRIDGE_ENDPOINT,
    LOW_LATENCY,
    LatestValue,
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    peer_connect,
    zenoh_config,
)
from pew_runtime.wire.types import Clock, Scan
from sim_bridge.stack.launch import Launcher

pytestmark = pytest.mark.timeout(60)


def get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def prime(pub: Publisher, sub: LatestValue, msg: Any, then: Any = None) -> None:
    """Publish until the subscriber hears it (declarations propagate asynchronously). With
    ``then``: publish that once and wait for it, so the copies of ``msg`` still in flight have
    landed before it (one publisher's samples arrive in order) and counts taken afterwards are
    exact."""
    assert wait_until(lambda: pub.put(msg) or sub.latest() is not None)
    if then is not None:
        pub.put(then)
        assert wait_until(lambda: (got := sub.latest()) is not None and got.value == then)


def bridge_config(port: int) -> zenoh.Config:
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert check_network_rule(conf) == []
    return conf


def peer_config(port: int) -> zenoh.Config:
    conf = zenoh_config(connect=peer_connect(port))
    assert check_network_rule(conf) == []
    return conf


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------


def test_default_config_obeys_the_network_rule() -> None:
    conf = zenoh_config()
    assert check_network_rule(conf) == []
    assert get(conf, "mode") == "peer"
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is True
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(conf, "connect/endpoints") == [BRIDGE_ENDPOINT] == ["tcp/127.0.0.1:7447"]
    # A process started before the bridge keeps retrying in the background.
    assert get(conf, "connect/timeout_ms") == -1
    assert get(conf, "connect/exit_on_failure") is False
    assert get(conf, "connect/retry")["period_max_ms"] <= 1000
    assert get(conf, "transport/unicast/lowlatency") is False


def test_bridge_role_listens_on_7447() -> None:
    conf = zenoh_config(listen=bridge_listen(), connect=[])
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(conf, "connect/endpoints") == []


def test_low_latency_option() -> None:
    conf = zenoh_config(low_latency=True)
    for key, value in LOW_LATENCY.items():
        assert get(conf, key) == value


def test_check_network_rule_flags_violations() -> None:
    assert check_network_rule(zenoh.Config()) != []  # zenoh's defaults: multicast, [::]:0
    wide = zenoh_config(listen=["tcp/0.0.0.0:0"], connect=["tcp/192.0.2.1:7447"])
    problems = check_network_rule(wide)
    assert any("0.0.0.0" in p for p in problems)
    assert any("192.0.2.1" in p for p in problems)


def test_bad_mode() -> None:
    with pytest.raises(ValueError, match="mode"):
        zenoh_config(mode="broker")


def test_user_config_file_wins(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        textwrap.dedent(
            """\
            {
              // JSON5: comments and trailing commas are fine
              mode: "client",
              connect: { endpoints: ["tcp/127.0.0.1:17447"], },
            }
            """
        )
    )
    conf = zenoh_config(config_file=path)
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:17447"]
    # What the file leaves alone still gets the safe defaults.
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert check_network_rule(conf) == []


def test_user_config_file_may_enable_multicast(tmp_path: Path) -> None:
    # Pointing the robot at a real network is the user's explicit choice; we only report it.
    path = tmp_path / "zenoh.json5"
    path.write_text("{ scouting: { multicast: { enabled: true } } }")
    conf = zenoh_config(config_file=path)
    assert get(conf, "scouting/multicast/enabled") is True
    assert check_network_rule(conf) == ["multicast scouting is not disabled"]


# ----------------------------------------------------------------------------------------------
# Pub/sub between two sessions in one process
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def session_pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    port = free_loopback_port()
    with open_session(bridge_config(port)) as bridge, open_session(peer_config(port)) as peer:
        assert wait_until(lambda: len(list(peer.info.peers_zid())) == 1)
        yield bridge, peer


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_every_message_type_over_zenoh(
    session_pair: tuple[zenoh.Session, zenoh.Session], msg: Any
) -> None:
    bridge, peer = session_pair
    key = f"test/pubsub/{type(msg).__name__}"
    with LatestValue(bridge, key, type(msg)) as sub, Publisher(peer, key) as pub:
        prime(pub, sub, msg)
        got = sub.latest()
        assert got is not None
        assert got.value == msg
        assert sub.decode_errors == 0


def test_latest_value_keeps_only_the_newest(
    session_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    bridge, peer = session_pair
    key = "test/latest"
    # BLOCK, not the control default DROP: 100 back-to-back puts may fill the queue, and this
    # test counts arrivals (it failed once with 35 of 100 under DROP).
    block = zenoh.CongestionControl.BLOCK
    with (
        LatestValue(bridge, key, Clock) as sub,
        Publisher(peer, key, congestion_control=block) as pub,
    ):
        prime(pub, sub, Clock(stamp=-2.0), then=Clock(stamp=-1.0))
        before = sub.received
        for i in range(100):
            pub.put(Clock(stamp=float(i)))
        assert wait_until(lambda: (got := sub.latest()) is not None and got.value.stamp == 99.0)
        got = sub.latest()
        assert got is not None
        assert sub.received - before == 100  # every sample arrived, only the last is kept
        assert got.seq == sub.received
        assert 0.0 <= sub.age_s() < 5.0


def test_latest_value_counts_bad_bytes_and_keeps_the_last_good(
    session_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    bridge, peer = session_pair
    key = "test/garbage"
    with LatestValue(bridge, key, Clock) as sub, Publisher(peer, key) as pub:
        prime(pub, sub, Clock(stamp=1.0), then=Clock(stamp=1.5))
        good = sub.latest()
        for payload in (b"", b"\x00\x01\x00\x00\x01", b"garbage!" * 10, encode(SAMPLES[0])):
            pub.put_bytes(payload)
        assert wait_until(lambda: sub.decode_errors == 4)
        assert sub.latest() == good
        assert "Clock" in sub.last_error


def test_wait_newer(session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    bridge, peer = session_pair
    key = "test/wait"
    with LatestValue(bridge, key, Clock) as sub, Publisher(peer, key) as pub:
        prime(pub, sub, Clock(stamp=-1.0), then=Clock(stamp=0.0))
        seq = sub.latest().seq  # type: ignore[union-attr]
        assert sub.wait_newer(seq, timeout=0.05) is None
        timer = threading.Timer(0.1, lambda: pub.put(Clock(stamp=42.0)))
        timer.start()
        got = sub.wait_newer(seq, timeout=5.0)
        timer.join()
        assert got is not None and got.seq > seq


def test_latest_value_with_fake_clock(
    session_pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    bridge, peer = session_pair
    key = "test/fakeclock"
    now = [1_000_000_000]
    with (
        LatestValue(bridge, key, Clock, clock_ns=lambda: now[0]) as sub,
        Publisher(peer, key) as pub,
    ):
        assert sub.age_s() == float("inf")
        assert wait_until(lambda: pub.put(Clock(stamp=0.0)) or sub.latest() is not None)
        assert sub.latest().received_ns == 1_000_000_000  # type: ignore[union-attr]
        now[0] += 250_000_000
        assert sub.age_s() == pytest.approx(0.25)


# ----------------------------------------------------------------------------------------------
# Across processes, late starts and peers going away
# ----------------------------------------------------------------------------------------------

PUBLISHER_SCRIPT = """
import sys, time
from pew_runtime.wire.types import Scan
from pew_runtime.wire.transport import Publisher, open_session, peer_connect, zenoh_config

sys.path.insert(0, sys.argv[3])
from helpers import SAMPLES

port, key = int(sys.argv[1]), sys.argv[2]
conf = zenoh_config(connect=peer_connect(port))
with open_session(conf) as session, Publisher(session, key) as pub:
    end = time.monotonic() + 20
    while time.monotonic() < end:
        pub.put(SAMPLES[0])
        time.sleep(0.02)
"""


def test_subprocess_publisher() -> None:
    port, key = free_loopback_port(), "test/subprocess/scan"
    tests_dir = str(Path(__file__).resolve().parent)
    with open_session(bridge_config(port)) as bridge, LatestValue(bridge, key, Scan) as sub:
        with Launcher() as launcher:
            launcher.start("publisher", [sys.executable, "-c", PUBLISHER_SCRIPT, str(port), key,
                                         tests_dir])  # fmt: skip
            launcher.wait_for(lambda: sub.received >= 3, "fewer than 3 samples", 20.0)
        got = sub.latest()
        assert got is not None
        assert got.value == SAMPLES[0]
        assert sub.decode_errors == 0


def test_close_is_idempotent(session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    bridge, _ = session_pair
    sub, pub = LatestValue(bridge, "test/close", Clock), Publisher(bridge, "test/close")
    for _ in range(2):
        sub.close()
        pub.close()


def test_a_second_bridge_on_a_busy_port_fails_loudly() -> None:
    port = free_loopback_port()
    with open_session(bridge_config(port)), pytest.raises(zenoh.ZError, match="in use"):
        zenoh.open(bridge_config(port))


def test_subscriber_started_before_the_listening_peer_connects() -> None:
    port, key = free_loopback_port(), "test/late/clock"
    with open_session(peer_config(port)) as early, LatestValue(early, key, Clock) as sub:
        time.sleep(0.5)  # real time: connect attempts to the absent bridge fail and are retried
        assert sub.received == 0
        with open_session(bridge_config(port)) as late, Publisher(late, key) as pub:
            assert wait_until(lambda: pub.put(Clock(stamp=1.0)) or sub.received > 0, 5.0)
    assert decode(Clock, encode(sub.latest().value)).stamp == 1.0  # type: ignore[union-attr]


def test_peers_keep_talking_after_the_bridge_goes_away() -> None:
    # Gossip links the two peers directly, so losing the 7447 peer does not cut them off.
    port, key = free_loopback_port(), "test/gossip/clock"
    bridge = zenoh.open(bridge_config(port))
    try:
        with open_session(peer_config(port)) as a, open_session(peer_config(port)) as b:
            assert wait_until(lambda: len(list(b.info.peers_zid())) == 2)
            with LatestValue(b, key, Clock) as sub, Publisher(a, key) as pub:
                assert wait_until(lambda: pub.put(Clock(stamp=0.0)) or sub.received > 0)
                bridge.close()
                assert wait_until(lambda: len(list(b.info.peers_zid())) == 1)
                before = sub.received
                assert wait_until(lambda: pub.put(Clock(stamp=2.0)) or sub.received > before)
                assert sub.latest().value.stamp == 2.0  # type: ignore[union-attr]
    finally:
        if not bridge.is_closed():
            bridge.close()

"""Fixtures shared by the test modules: a free loopback port, and zenoh sessions in the bridge
and peer roles on it (multicast off, 127.0.0.1 only). Plain helpers are in ``helpers.py``."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from pew_runtime.wire.transport import (
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    peer_connect,
    zenoh_config,
)


@pytest.fixture()
def port() -> int:
    return free_loopback_port()


@pytest.fixture()
def bridge(port: int) -> Iterator[zenoh.Session]:
    """The test's session in the bridge role (everyone else connects to its port)."""
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert check_network_rule(conf) == []
    with open_session(conf) as session:
        yield session


@pytest.fixture()
def peer(port: int) -> Iterator[zenoh.Session]:
    conf = zenoh_config(connect=peer_connect(port))
    assert check_network_rule(conf) == []
    with open_session(conf) as session:
        yield session

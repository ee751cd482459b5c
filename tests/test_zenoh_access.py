"""configs/zenoh-secure.json5: who may talk to the robot. The router loads the shipped file,
every other process is its client and logs in as itself (``zenoh.credentials_file``); a peer
without a login gets no session, and a logged-in one may only do what its role may (loopback
only, multicast and gossip scouting off; the logins are made here, none is shipped)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
import zenoh
from helpers import OPEN_ROOM, SPEC, stub_models, wait_until

from pew_runtime.node.config import ConfigError, RuntimeConfig, ZenohConfig
from pew_runtime.node.zenoh_checks import checked_zenoh_config
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.codec import encode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    check_network_rule,
    free_loopback_port,
    open_session,
    read_credentials,
    zenoh_config,
)
from pew_runtime.wire.types import GoalPose, Scan, WheelCommand

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ROUTER = CONFIGS / "zenoh-secure.json5"
PLACEHOLDER_DICTIONARY = "/etc/pew-nav/zenoh-users.txt"
SHIPPED_ENDPOINT = "tcp/127.0.0.1:7447"
NS = "acl"
USERS = {"driver": "robot-driver", "operator": "operator", "runtime": "pew-runtime"}
QUERY_TIMEOUT_S = 1.0


@pytest.fixture
def secure(tmp_path: Path) -> tuple[Path, dict[str, Path], int]:
    """The shipped router file on a free port with its dictionary in ``tmp_path``, and one
    login file per role."""
    text = ROUTER.read_text()
    assert PLACEHOLDER_DICTIONARY in text and SHIPPED_ENDPOINT in text
    port = free_loopback_port()
    logins, lines = {}, []
    for role, user in USERS.items():
        password = f"test-only-{role}-{tmp_path.name}"
        lines.append(f"{user}:{password}\n")
        logins[role] = tmp_path / f"{role}.login"
        logins[role].write_text(f"{user}:{password}\n")
    (tmp_path / "users.txt").write_text("".join(lines))
    router = tmp_path / "zenoh-secure.json5"
    text = text.replace(PLACEHOLDER_DICTIONARY, str(tmp_path / "users.txt"))
    router.write_text(text.replace(SHIPPED_ENDPOINT, f"tcp/127.0.0.1:{port}"))
    return router, logins, port


def _replies(session: zenoh.Session, key: str) -> list[bytes]:
    return [
        r.ok.payload.to_bytes()
        for r in session.get(key, payload=b"{}", timeout=QUERY_TIMEOUT_S)
        if r.ok is not None
    ]


def _scan(stamp: float) -> bytes:
    return encode(Scan.for_spec(stamp, OPEN_ROOM, SPEC))


def test_only_logged_in_roles_may_do_their_part(secure) -> None:
    router_file, logins, port = secure
    connect = (f"tcp/127.0.0.1:{port}",)
    k = keys(NS)
    reset_key = f"{NS}/sim/reset"

    def client(role: str) -> zenoh.Config:
        return zenoh_config("client", [], connect, credentials_file=logins[role])

    # the runtime's session as pew-nav run builds it from configs/runtime-secure.toml's settings
    shipped = tomllib.loads((CONFIGS / "runtime-secure.toml").read_text())["zenoh"]
    z = ZenohConfig(**{**shipped, "connect": connect, "credentials_file": str(logins["runtime"])})
    rt_conf = checked_zenoh_config(z)
    router_conf = zenoh_config(config_file=router_file)
    for conf in (router_conf, rt_conf, client("driver")):
        assert check_network_rule(conf) == []
    seen: dict[str, list[bytes]] = {"goal": [], "scan": [], "cmd_wheels": []}

    def collect(name: str):
        return lambda sample: seen[name].append(sample.payload.to_bytes())

    with (
        open_session(router_conf),  # zenohd, or pew-nav sim as the router
        open_session(client("driver")) as driver,
        open_session(rt_conf) as rt_session,
        open_session(client("operator")) as operator,
        open_session(zenoh_config(listen=[], connect=connect)) as anonymous,  # no login
    ):
        driver.declare_queryable(reset_key, lambda q: q.reply(reset_key, b"reset done"))
        driver.declare_subscriber(k.cmd_wheels, collect("cmd_wheels"))
        runtime = zenoh_runtime(rt_session, stub_models(), SPEC, RuntimeConfig(namespace=NS))
        rt_session.declare_subscriber(k.goal, collect("goal"))  # beside the runtime's own
        rt_session.declare_subscriber(k.scan, collect("scan"))
        goal = runtime.inputs.goal

        def sent(session: zenoh.Session, name: str, payload: bytes) -> bool:
            session.put(getattr(k, name), payload)
            return payload in seen[name]

        def arrives(session: zenoh.Session, name: str, payload: bytes) -> bool:
            return wait_until(lambda: sent(session, name, payload), 5)

        # allowed: the driver's scans, the operator's goals and resets, the runtime's commands
        # (sent again until the subscriptions have reached the router)
        assert arrives(driver, "scan", _scan(0.1))
        assert arrives(operator, "goal", encode(GoalPose(1.0, 2.0, 0.0)))
        assert arrives(rt_session, "cmd_wheels", encode(WheelCommand(1.0, 0.5, 0.5)))
        assert _replies(operator, reset_key) == [b"reset done"]

        # refused: each role's message on another role's topic, and all of an anonymous
        # peer's. (A session's own messages reach its own subscribers inside the process, so
        # each is checked where another role listens.) Each client then sends an allowed
        # message on the same link, in order: once those are in, the refused ones would be.
        refused = {
            "goal": [encode(GoalPose(20.0 + i, 9.0, 9.0)) for i in range(2)],
            "scan": [_scan(0.2), _scan(0.25)],
            "cmd_wheels": [encode(WheelCommand(20.0 + i, 9.0, 9.0)) for i in range(2)],
        }
        for session, name, payload in [
            (driver, "goal", refused["goal"][0]),
            (operator, "scan", refused["scan"][0]),
            (operator, "cmd_wheels", refused["cmd_wheels"][0]),
            (anonymous, "goal", refused["goal"][1]),
            (anonymous, "scan", refused["scan"][1]),
            (anonymous, "cmd_wheels", refused["cmd_wheels"][1]),
        ]:
            session.put(getattr(k, name), payload)
        assert _replies(rt_session, reset_key) == []  # sim/reset answers the operator only
        assert _replies(anonymous, reset_key) == []
        markers = {
            "scan": (driver, _scan(0.3)),
            "goal": (operator, encode(GoalPose(3.0, 2.0, 0.0))),
            "cmd_wheels": (rt_session, encode(WheelCommand(3.0, 0.5, 0.5))),
        }
        for name, (session, payload) in markers.items():
            session.put(getattr(k, name), payload)
        assert wait_until(lambda: all(p in seen[n] for n, (_, p) in markers.items()), 5), seen
        for name, payloads in refused.items():
            assert not set(payloads) & set(seen[name]), f"a refused {name} arrived"
        assert goal.latest().value.stamp == 3.0  # the runtime's input: the operator's goal
        assert _replies(operator, reset_key) == [b"reset done"]
        # the anonymous peer never had a session with anyone
        assert list(anonymous.info.routers_zid()) == [] and list(anonymous.info.peers_zid()) == []
        runtime.inputs.close()


def test_a_login_file_is_one_user_password_line(tmp_path: Path) -> None:
    path = tmp_path / "x.login"
    path.write_text("operator:s3cret:with:colons\n")
    assert read_credentials(path) == ("operator", "s3cret:with:colons")
    for bad in ("", "operator\n", "operator:\n", ":pw\n", "a:b\nc:d\n"):
        path.write_text(bad)
        with pytest.raises(ValueError, match="must hold one line 'user:password'") as info:
            read_credentials(path)
        assert "s3cret" not in str(info.value)


def test_pew_nav_run_refuses_a_bad_login_file_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.login"
    path.write_text("no-colon-here\n")
    for file, reason in (
        (path, "must hold one line 'user:password'"),
        ("/dev/zero", "is not a regular file"),
    ):
        with pytest.raises(ConfigError, match=f"zenoh.credentials_file {file} {reason}"):
            checked_zenoh_config(ZenohConfig(credentials_file=str(file)))

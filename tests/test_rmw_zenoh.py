"""The rmw_zenoh key layout (pew_runtime.wire.rmw_zenoh) against rmw_zenoh's design document: data
keys, liveliness tokens and the attachment, with golden keys from the document and RIHS01 type
hashes computed here by an independent REP 2016 implementation (not rosbags'); then a fake
rmw_zenoh robot over loopback zenoh that sees the runtime in its graph and drives from it."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time

import numpy as np
import pytest
from helpers import OPEN_ROOM, SPEC, stub_models, wait_until

from pew_runtime.node.config import ConfigError, RuntimeConfig, ZenohConfig
from pew_runtime.node.navigator import NavState
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.rmw_zenoh import (
    Attachment,
    Node,
    TypeHashError,
    data_key,
    dds_type_name,
    parse_attachment,
    robot_type_hashes,
    type_hash,
)
from pew_runtime.wire.transport import bridge_listen, free_loopback_port, open_session, zenoh_config
from pew_runtime.wire.types import GoalPose, Odometry, Scan, Twist, WheelCommand

pytestmark = pytest.mark.timeout(60)

# ---------------------------------------------------------------------------------------------
# REP 2016 (RIHS01), independently: sha256 of the JSON type description, referenced types sorted
# ---------------------------------------------------------------------------------------------

NESTED, INT32, UINT32, FLOAT32, FLOAT64, STRING, SEQUENCE = 1, 6, 7, 10, 11, 17, 144
FIELDS = {
    "builtin_interfaces/msg/Time": [("sec", INT32, ""), ("nanosec", UINT32, "")],
    "std_msgs/msg/Header": [
        ("stamp", NESTED, "builtin_interfaces/msg/Time"),
        ("frame_id", STRING, ""),
    ],
    "std_msgs/msg/String": [("data", STRING, "")],
    "sensor_msgs/msg/LaserScan": [("header", NESTED, "std_msgs/msg/Header")]
    + [
        (n, FLOAT32, "")
        for n in (
            "angle_min",
            "angle_max",
            "angle_increment",
            "time_increment",
            "scan_time",
            "range_min",
            "range_max",
        )
    ]
    + [("ranges", FLOAT32 + SEQUENCE, ""), ("intensities", FLOAT32 + SEQUENCE, "")],
    "sensor_msgs/msg/JointState": [
        ("header", NESTED, "std_msgs/msg/Header"),
        ("name", STRING + SEQUENCE, ""),
        ("position", FLOAT64 + SEQUENCE, ""),
        ("velocity", FLOAT64 + SEQUENCE, ""),
        ("effort", FLOAT64 + SEQUENCE, ""),
    ],
    "geometry_msgs/msg/Vector3": [("x", FLOAT64, ""), ("y", FLOAT64, ""), ("z", FLOAT64, "")],
    "geometry_msgs/msg/Twist": [
        ("linear", NESTED, "geometry_msgs/msg/Vector3"),
        ("angular", NESTED, "geometry_msgs/msg/Vector3"),
    ],
    "geometry_msgs/msg/TwistStamped": [
        ("header", NESTED, "std_msgs/msg/Header"),
        ("twist", NESTED, "geometry_msgs/msg/Twist"),
    ],
}


def rihs01(name: str) -> str:
    def describe(n: str) -> dict:
        fields = [
            {
                "name": f,
                "type": {"type_id": t, "capacity": 0, "string_capacity": 0, "nested_type_name": nt},
            }
            for f, t, nt in FIELDS[n]
        ]
        return {"type_name": n, "fields": fields}

    refs, todo = set(), [name]
    while todo:
        for _, _, nested in FIELDS[todo.pop()]:
            if nested and nested not in refs:
                refs.add(nested)
                todo.append(nested)
    doc = {"type_description": describe(name), "referenced_type_descriptions": [
        describe(r) for r in sorted(refs)]}  # fmt: skip
    return "RIHS01_" + hashlib.sha256(json.dumps(doc, separators=(", ", ": ")).encode()).hexdigest()


# From rmw_zenoh's design document (docs/design.md), verbatim.
CHATTER_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
DOC_KEYS = {
    "chatter": f"0/chatter/std_msgs::msg::dds_::String_/{CHATTER_HASH}",
    "robot1": f"0/robot1/chatter/std_msgs::msg::dds_::String_/{CHATTER_HASH}",
}
DOC_LISTENER = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DOC_TALKER_PUB = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{CHATTER_HASH}/::,7:,:,:,,"
)


def test_the_independent_hash_reproduces_the_design_documents() -> None:
    assert rihs01("std_msgs/msg/String") == CHATTER_HASH


@pytest.mark.parametrize("ros_type", sorted(set(FIELDS) - {"builtin_interfaces/msg/Time"}))
def test_type_hashes_match_rep_2016(ros_type: str) -> None:
    assert type_hash(ros_type) == rihs01(ros_type)


def test_keys_and_tokens_match_the_design_document() -> None:
    assert data_key(0, "/chatter", "std_msgs/msg/String") == DOC_KEYS["chatter"]
    assert data_key(0, "/robot1/chatter", "std_msgs/msg/String") == DOC_KEYS["robot1"]
    assert data_key(0, "/chatter", "std_msgs/msg/String", any_hash=True).endswith("String_/*")
    assert Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", "listener").token() == DOC_LISTENER
    talker = Node(2, "8b20917502ee955ac4476e0266340d5c", "talker")
    assert talker.entity_token(10, "MP", "/chatter", "std_msgs/msg/String", depth=7) == (
        DOC_TALKER_PUB
    )
    node = Node(0, "ab", "pew_runtime", "/robot0")
    ns = node.entity_token(3, "MS", "/robot0/scan", "sensor_msgs/msg/LaserScan")
    assert ns.startswith("@ros2_lv/0/ab/0/3/MS/%/%robot0/pew_runtime/%robot0%scan/")
    assert (
        dds_type_name("geometry_msgs/msg/TwistStamped") == "geometry_msgs::msg::dds_::TwistStamped_"
    )


def test_the_attachment_is_seq_stamp_and_gid() -> None:
    gid = bytes(range(16))
    attach = Attachment(gid)
    first, second = attach(), attach()
    assert len(first) == 33 and first[16] == 16 and first[17:] == gid
    assert int.from_bytes(first[:8], "little") == 1 and int.from_bytes(second[:8], "little") == 2
    seq, stamp, got = parse_attachment(second)
    assert seq == 2 and got == gid and abs(stamp - time.time_ns()) < 5e9


def test_config_refuses_bad_layouts() -> None:
    with pytest.raises(ConfigError, match="key_layout must be one of"):
        ZenohConfig(key_layout="dds")
    with pytest.raises(ConfigError, match="domain_id"):
        ZenohConfig(domain_id=300)


def test_an_rmw_zenoh_robot_sees_the_runtime_and_drives_from_it() -> None:
    port = free_loopback_port()
    domain = 7
    robot_conf = zenoh_config(listen=bridge_listen(port), connect=[])
    cfg = RuntimeConfig(namespace="robot0")
    z = dataclasses.replace(
        cfg.zenoh, connect=(f"tcp/127.0.0.1:{port}",), key_layout="rmw_zenoh", domain_id=domain
    )
    cfg = dataclasses.replace(cfg, zenoh=z)

    # The robot's keys, built from the design document's format and the hashes above.
    def key(topic: str, ros_type: str) -> str:
        return f"{domain}/robot0/{topic}/{dds_type_name(ros_type)}/{rihs01(ros_type)}"

    stubs = stub_models(action=SPEC.subgoals.n_grid)
    models = {"hl-lidar": stubs["hl"], "ll": stubs["ll"]}
    heard: list[tuple[bytes, bytes]] = []
    with open_session(robot_conf) as robot:
        sub = robot.declare_subscriber(
            key("cmd_wheels", "sensor_msgs/msg/JointState"),
            lambda s: heard.append((s.payload.to_bytes(), s.attachment.to_bytes())),
        )
        scan_key = key("scan", "sensor_msgs/msg/LaserScan")
        odom_key = f"{domain}/robot0/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
        goal_key = f"{domain}/robot0/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/" + type_hash(
            "geometry_msgs/msg/PoseStamped"
        )
        with (
            open_session(zenoh_config(connect=list(z.connect))) as session,
            zenoh_runtime(session, models, SPEC, cfg) as rt,
        ):
            tokens: list[str] = []
            assert wait_until(
                lambda: (
                    tokens.extend(
                        str(r.ok.key_expr) for r in robot.liveliness().get(f"@ros2_lv/{domain}/**")
                    )
                    or any("/NN/" in t for t in tokens)
                ),
                10,
            )
            zid = str(session.zid())
            assert f"@ros2_lv/{domain}/{zid}/0/0/NN/%/%robot0/pew_runtime" in tokens
            assert any(
                t.endswith(f"/MS/%/%robot0/pew_runtime/%robot0%scan/sensor_msgs::msg::dds_::"
                           f"LaserScan_/{rihs01('sensor_msgs/msg/LaserScan')}/::,10:,:,:,,")
                for t in tokens
            )  # fmt: skip
            assert any("/MP/%/%robot0/pew_runtime/%robot0%cmd_wheels/" in t for t in tokens)
            goal = GoalPose(stamp=1.0, x=3.0, y=0.0)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 10 and not any(
                decode(WheelCommand, p).left != 0.0 for p, _ in heard
            ):
                t = round(time.monotonic() - t0, 3)
                robot.put(odom_key, encode(Odometry(t, 0.0, 0.0, 0.0)))
                robot.put(scan_key, encode(Scan.for_spec(t, OPEN_ROOM, SPEC)))
                robot.put(goal_key, encode(goal))
                time.sleep(0.05)  # a 20 Hz robot
            assert rt.state() == NavState.NAVIGATING
        gone: list[str] = []

        def left() -> bool:  # the stop's zero heard, and the runtime's tokens gone
            gone[:] = [str(r.ok.key_expr) for r in robot.liveliness().get(f"@ros2_lv/{domain}/**")]
            stopped = bool(heard) and decode(WheelCommand, heard[-1][0]).left == 0.0
            return stopped and not [t for t in gone if zid in t]

        assert wait_until(left)
        sub.undeclare()
    assert heard and any(decode(WheelCommand, p).left != 0.0 for p, _ in heard)
    seqs = [parse_attachment(a)[0] for _, a in heard]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # one counter per publisher
    assert len({parse_attachment(a)[2] for _, a in heard}) == 1
    assert decode(WheelCommand, heard[-1][0]).left == 0.0  # the stop's zero, last
    assert not [t for t in gone if zid in t]  # the runtime left the graph with its session
    assert np.isfinite([decode(WheelCommand, p).left for p, _ in heard]).all()


def test_gids_are_rmw_zenohs_xxh3_of_the_token() -> None:
    """XXH3-128 of the empty input is 0x99aa06d3014798d8_6001c324468d497f (xxHash's own test
    vector): the GID carries the low 64 bits first, then the high 64, each little-endian."""
    from pew_runtime.wire.rmw_zenoh import gid_of

    assert gid_of("") == bytes.fromhex("7f498d4624c30160d8984701d306aa99")


# Liveliness tokens of a stock TurtleBot's base driver as each distro's rmw_zenoh declares them
# (the layout above; Humble writes TypeHashNotSupported where later distros put RIHS01).
def _driver_tokens(hashes: str, zid: str = "0123456789abcdef0123456789abcdef") -> list[str]:
    node = Node(0, zid, "turtlebot3_node", hashes=hashes)
    return [
        node.token(),
        node.entity_token(1, "MS", "/cmd_vel", "geometry_msgs/msg/Twist"),
        node.entity_token(2, "MP", "/scan", "sensor_msgs/msg/LaserScan"),
    ]


def test_humble_keys_and_tokens_carry_no_type_hash() -> None:
    assert data_key(0, "/cmd_vel", "geometry_msgs/msg/Twist", hashes="none") == (
        "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    )
    sub = _driver_tokens("none")[1]
    assert sub.endswith(
        "/%cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported/::,10:,:,:,,"
    )
    with pytest.raises(ValueError, match="type hashes are one of"):
        type_hash("geometry_msgs/msg/Twist", "sha1")


def test_the_robots_convention_is_read_from_its_tokens() -> None:
    assert robot_type_hashes(_driver_tokens("none")) == "none"
    assert robot_type_hashes(_driver_tokens("rihs01")) == "rihs01"
    ours = "ffffffffffffffffffffffffffffffff"
    # our own tokens do not count: only the robot's entities say what the robot speaks
    assert robot_type_hashes(_driver_tokens("none") + _driver_tokens("rihs01", ours), ours) == (
        "none"
    )
    with pytest.raises(TypeHashError, match="with and without type hashes"):
        robot_type_hashes(_driver_tokens("none") + _driver_tokens("rihs01", "ab" * 16))
    with pytest.raises(TypeHashError, match="no ROS 2 publisher or subscription"):
        robot_type_hashes([_driver_tokens("none")[0]])  # a node token alone says nothing
    with pytest.raises(ConfigError, match="type_hash must be one of"):
        ZenohConfig(type_hash="humble")


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_a_humble_or_jazzy_base_gets_commands_on_its_own_key(distro: str) -> None:
    """A fake base on loopback zenoh declares its driver's tokens as its distro's rmw_zenoh
    does and listens on the one cmd_vel key that distro uses; the runtime, with
    zenoh.type_hash = "auto", reads the convention off those tokens and drives it."""
    hashes = {"humble": "none", "jazzy": "rihs01"}[distro]
    port, domain = free_loopback_port(), 3
    cfg = RuntimeConfig(namespace="")
    z = dataclasses.replace(
        cfg.zenoh,
        connect=(f"tcp/127.0.0.1:{port}",),
        key_layout="rmw_zenoh",
        domain_id=domain,
        type_hash="auto",
    )
    cfg = dataclasses.replace(
        cfg, zenoh=z, navigation=dataclasses.replace(cfg.navigation, cmd_vel="twist")
    )
    stubs = stub_models(action=SPEC.subgoals.n_grid)
    models = {"hl-lidar": stubs["hl"], "ll": stubs["ll"]}
    heard: list[bytes] = []
    with open_session(zenoh_config(listen=bridge_listen(port), connect=[])) as robot:
        driver = Node(domain, str(robot.zid()), "turtlebot3_node", hashes=hashes)
        tokens = [
            robot.liveliness().declare_token(t)
            for t in (
                driver.token(),
                driver.entity_token(1, "MS", "/cmd_vel", "geometry_msgs/msg/Twist"),
                driver.entity_token(2, "MP", "/scan", "sensor_msgs/msg/LaserScan"),
            )
        ]
        cmd_key = data_key(domain, "/cmd_vel", "geometry_msgs/msg/Twist", hashes=hashes)
        sub = robot.declare_subscriber(cmd_key, lambda s: heard.append(s.payload.to_bytes()))
        scan_key = data_key(domain, "/scan", "sensor_msgs/msg/LaserScan", hashes=hashes)
        odom_key = data_key(domain, "/odom", "nav_msgs/msg/Odometry", hashes=hashes)
        goal_key = data_key(domain, "/goal_pose", "geometry_msgs/msg/PoseStamped", hashes=hashes)
        with (
            open_session(zenoh_config(connect=list(z.connect))) as session,
            zenoh_runtime(session, models, SPEC, cfg) as rt,
        ):
            t0 = time.monotonic()
            while time.monotonic() - t0 < 10 and not any(_moving(decode(Twist, p)) for p in heard):
                t = round(time.monotonic() - t0, 3)
                robot.put(odom_key, encode(Odometry(t, 0.0, 0.0, 0.0)))
                robot.put(scan_key, encode(Scan.for_spec(t, OPEN_ROOM, SPEC)))
                robot.put(goal_key, encode(GoalPose(stamp=1.0, x=3.0, y=0.0)))
                time.sleep(0.05)  # the robot's sensor rate: real time is what drives it
            assert rt.state() == NavState.NAVIGATING
        sub.undeclare()
        for token in tokens:
            token.undeclare()
    assert any(_moving(decode(Twist, p)) for p in heard), f"{distro}: no command on {cmd_key}"


def _moving(cmd: Twist) -> bool:
    return cmd.vx != 0.0 or cmd.wz != 0.0

"""``pew-nav doctor`` against fake robots on loopback zenoh: a robot that matches its profile
passes (exit 0), one whose camera topic, lidar mount, type hashes or cmd_vel type differ fails
with the check named (exit 1)."""

from __future__ import annotations

import math
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
import zenoh.ext as zenoh_ext

from pew_runtime.cli.args import Command
from pew_runtime.node import doctor, subcommands
from pew_runtime.wire.codec import encode
from pew_runtime.wire.rmw_zenoh import Node, data_key
from pew_runtime.wire.transport import bridge_listen, free_loopback_port, open_session, zenoh_config
from pew_runtime.wire.types import Odometry, Scan, TFMessage, Transform
from tests.helpers import OPEN_ROOM, REPO, SPEC, FakeRobot

LISTEN = ["--listen-s", "1.5"]


def _latched(session: zenoh.Session, key: str, mount: tuple[float, float, float], frame: str):
    """tf_static as robot_state_publisher leaves it: sent once, kept in a publisher cache."""
    pub = zenoh_ext.declare_advanced_publisher(
        session, key, cache=zenoh_ext.CacheConfig(1), publisher_detection=True
    )
    x, y, yaw = mount
    pub.put(encode(TFMessage([Transform(0.0, "base_link", frame, x=x, y=y, yaw=yaw)])))
    return pub


def _robot(port: int):
    """The robot's session, listening on ``port``, timestamped as rmw_zenoh's default config
    (zenoh's AdvancedPublisher needs it)."""
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    conf.insert_json5("timestamping/enabled", "true")
    return open_session(conf)


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "mine.toml"
    path.write_text(text)
    return path


def test_a_robot_that_matches_its_profile_passes(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ns = f"d{port}"
    mine = _config(tmp_path, f'namespace = "{ns}"\n[topics]\nimage = "camera/image_raw"\n')
    with _robot(port) as bridge, FakeRobot(bridge, ns) as robot:
        static = _latched(bridge, f"{ns}/tf_static", (-0.04, 0.0, math.pi / 2), "rplidar_link")
        robot.scan_fn = lambda t: Scan.for_spec(t, OPEN_ROOM, SPEC, frame_id="rplidar_link")
        argv = ["--robot", "tb4-jazzy", "--config", str(mine), "--connect", f"tcp/127.0.0.1:{port}"]
        status = doctor.main([*argv, *LISTEN])
        static.undeclare()
    out = capsys.readouterr().out
    assert status == 0, out
    assert "PASS scan" in out and "frame_id rplidar_link" in out
    assert "PASS image" in out and "PASS odom" in out and "child_frame_id base_link" in out
    assert "PASS lidar mount" in out and "(-0.040, 0.000, yaw 1.571) from tf_static" in out
    assert "every required check passed" in out


def test_a_missing_camera_and_a_wrong_mount_fail(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ns = f"d{port}"
    mine = _config(tmp_path, f'namespace = "{ns}"\n')  # the profile's OAK-D topic: none here
    with _robot(port) as bridge, FakeRobot(bridge, ns) as robot:
        static = _latched(bridge, f"{ns}/tf_static", (-0.04, 0.0, 0.0), "rplidar_link")  # unturned
        robot.scan_fn = lambda t: Scan.for_spec(t, OPEN_ROOM, SPEC, frame_id="rplidar_link")
        argv = ["--robot", "tb4-jazzy", "--config", str(mine), "--connect", f"tcp/127.0.0.1:{port}"]
        status = doctor.main([*argv, *LISTEN])
        static.undeclare()
    out = capsys.readouterr().out
    assert status == 1, out
    assert f"FAIL image (/{ns}/oakd/rgb/preview/image_raw, sensor_msgs/msg/Image): not seen" in out
    assert "FAIL lidar mount" in out and "the profile says (-0.040, 0.000, yaw 1.571)" in out
    assert "PASS scan" in out and "2 check(s) failed" in out


@contextmanager
def _rmw_base(port: int, domain: int, hashes: str) -> Iterator[None]:
    """A TurtleBot3 Burger on rmw_zenoh: its driver's tokens (cmd_vel subscribed as Twist),
    scans in base_scan and odometry at 20 Hz, and a latched tf_static, keyed as its distro's
    rmw_zenoh keys them."""
    with _robot(port) as robot:
        driver = Node(domain, str(robot.zid()), "turtlebot3_node", hashes=hashes)
        tokens = [
            robot.liveliness().declare_token(t)
            for t in (
                driver.token(),
                driver.entity_token(1, "MS", "/cmd_vel", "geometry_msgs/msg/Twist"),
                driver.entity_token(2, "MP", "/scan", "sensor_msgs/msg/LaserScan"),
            )
        ]

        def key(topic: str, ros_type: str) -> str:
            return data_key(domain, topic, ros_type, hashes=hashes)

        tf_key = key("/tf_static", "tf2_msgs/msg/TFMessage")
        static = _latched(robot, tf_key, (-0.032, 0.0, 0.0), "base_scan")
        feeds: dict[str, Callable[[float], bytes]] = {
            key("/scan", Scan.ROS_TYPE): lambda t: encode(
                Scan.for_spec(t, OPEN_ROOM, SPEC, frame_id="base_scan")
            ),
            key("/odom", Odometry.ROS_TYPE): lambda t: encode(
                Odometry(t, 0.0, 0.0, 0.0, child_frame_id="base_footprint")
            ),
        }
        stop = threading.Event()

        def publish() -> None:
            t0 = time.monotonic()
            while not stop.wait(0.05):
                for k, fn in feeds.items():
                    robot.put(k, fn(round(time.monotonic() - t0, 3)))

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(2)
            static.undeclare()
            for token in tokens:
                token.undeclare()


@pytest.mark.parametrize("profile", ["tb3-burger-humble", "tb3-burger-jazzy"])
def test_a_humble_base_passes_its_profile_and_fails_the_jazzy_one(
    profile: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    port, domain = free_loopback_port(), 5
    mine = _config(tmp_path, f'[zenoh]\nkey_layout = "rmw_zenoh"\ndomain_id = {domain}\n')
    with _rmw_base(port, domain, "none"):
        argv = ["--robot", profile, "--config", str(mine), "--connect", f"tcp/127.0.0.1:{port}"]
        status = doctor.main([*argv, *LISTEN])
    out = capsys.readouterr().out
    assert "PASS lidar mount" in out and "base_scan: (-0.032, 0.000, yaw 0.000)" in out
    assert "child_frame_id base_footprint" in out
    if profile == "tb3-burger-humble":
        assert status == 0, out
        assert "type hash TypeHashNotSupported" in out
        assert (
            "PASS cmd_vel (/cmd_vel): the base subscribes geometry_msgs::msg::dds_::Twist_" in out
        )
    else:
        assert status == 1, out
        assert "FAIL scan" in out and "set zenoh.type_hash = 'none'" in out
        assert "FAIL cmd_vel" in out and "navigation.cmd_vel = 'twist-stamped'" in out


def test_doctor_is_a_registered_subcommand() -> None:
    """The entry point pyproject registers resolves to doctor.main (the installed metadata
    may predate it, so the table is read from pyproject itself)."""
    table = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["entry-points"]
    target = table["pew_nav.commands"]["doctor"]
    assert target == "pew_runtime.node.subcommands:doctor"
    command = subcommands.doctor
    assert isinstance(command, Command) and command.load() is doctor.main
    assert doctor.main(["--listen-s", "0"]) == 2
    assert doctor.main(["--robot", "nope"]) == 2
    assert np.isnan(doctor.Seen("x", Scan).rate_hz())

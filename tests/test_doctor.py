"""``pew-nav doctor`` against fake robots on loopback zenoh: a robot that matches its profile
passes (exit 0), one whose camera topic, lidar mount, type hashes or cmd_vel type differ fails
with the check named (exit 1); the runtime config it prints for a robot loads, passes the
doctor itself, and drives that robot with commands of the type its base takes."""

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
from pew_runtime.node.config import load_config
from pew_runtime.node.config_limits import check_limits
from pew_runtime.node.navigator import NavState
from pew_runtime.node.zenoh_checks import checked_zenoh_config
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.rmw_zenoh import Node, data_key
from pew_runtime.wire.transport import bridge_listen, free_loopback_port, open_session, zenoh_config
from pew_runtime.wire.types import (
    CompressedImage,
    GoalPose,
    Odometry,
    Scan,
    TFMessage,
    Transform,
    Twist,
    TwistStamped,
)
from tests.helpers import OPEN_ROOM, REPO, SPEC, FakeRobot, stub_models, wait_until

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
    toml = out.split("a runtime config that works for the robot heard:\n", 1)[1]
    assert 'cmd_vel = "twist-stamped"  # the base\'s type is not visible' in toml  # the profile's
    assert "camera = true  # sensor_msgs/msg/Image heard on" in toml
    assert "[topics]" not in toml  # camera/image_raw is the standard topic: no remap needed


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
    toml = out.split("a runtime config that works for the robot heard:\n", 1)[1]
    # the fake's camera is on the standard topic, not the profile's: the config reads it there
    assert f"camera = true  # sensor_msgs/msg/Image heard on /{ns}/camera/image_raw" in toml
    assert "oakd" not in toml
    assert 'mount = "tf"  # tf_static base_link -> rplidar_link: (-0.040, 0.000, yaw 0.000)' in toml


@contextmanager
def _feeding(session: zenoh.Session, feeds: dict[str, Callable[[float], bytes]]) -> Iterator[None]:
    """Publish each key's message at 20 Hz, stamped with the seconds since the start."""
    stop = threading.Event()

    def publish() -> None:
        t0 = time.monotonic()
        while not stop.wait(0.05):
            for k, fn in feeds.items():
                session.put(k, fn(round(time.monotonic() - t0, 3)))

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(2)


@contextmanager
def _rmw_base(port: int, domain: int, hashes: str, cmd: type = Twist) -> Iterator[list[bytes]]:
    """A TurtleBot3 Burger on rmw_zenoh: its driver's tokens (cmd_vel subscribed as ``cmd``),
    scans in base_scan and odometry at 20 Hz, and a latched tf_static, keyed as its distro's
    rmw_zenoh keys them. Yields the payloads its cmd_vel subscription (on the one key that
    distro's rmw_zenoh matches for ``cmd``) receives."""
    with _robot(port) as robot:
        driver = Node(domain, str(robot.zid()), "turtlebot3_node", hashes=hashes)
        tokens = [
            robot.liveliness().declare_token(t)
            for t in (
                driver.token(),
                driver.entity_token(1, "MS", "/cmd_vel", cmd.ROS_TYPE),
                driver.entity_token(2, "MP", "/scan", "sensor_msgs/msg/LaserScan"),
            )
        ]

        def key(topic: str, ros_type: str) -> str:
            return data_key(domain, topic, ros_type, hashes=hashes)

        heard: list[bytes] = []
        sub = robot.declare_subscriber(
            key("/cmd_vel", cmd.ROS_TYPE), lambda s: heard.append(s.payload.to_bytes())
        )

        tf_key = key("/tf_static", "tf2_msgs/msg/TFMessage")
        static = _latched(robot, tf_key, (-0.032, 0.0, 0.0), "base_scan")
        feeds: dict[str, Callable[[float], bytes]] = {
            key("/scan", Scan.ROS_TYPE): lambda t: encode(
                Scan.for_spec(t, OPEN_ROOM, SPEC, frame_id="base_scan")
            ),
            key("/odom", Odometry.ROS_TYPE): lambda t: encode(
                Odometry(t, 0.0, 0.0, 0.0, child_frame_id="base_footprint")
            ),
            # a goal 3 m ahead, as RViz would send it: what makes the runtime drive
            key("/goal_pose", GoalPose.ROS_TYPE): lambda t: encode(GoalPose(1.0, 3.0, 0.0)),
        }
        try:
            with _feeding(robot, feeds):
                yield heard
        finally:
            sub.undeclare()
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


@pytest.mark.parametrize(
    ("distro", "hashes", "cmd"), [("humble", "none", Twist), ("jazzy", "rihs01", TwistStamped)]
)
def test_the_printed_config_drives_a_humble_or_jazzy_base(
    distro: str, hashes: str, cmd: type, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """From a config that knows only the key layout and domain (the defaults' namespace
    robot0, a camera, rihs01, no cmd_vel), the doctor writes a config with the robot's own
    namespace, type hashes, cmd_vel type, no camera and the mount from tf_static; that file
    loads and passes the range checks, a second doctor run with it passes every check, and a
    runtime built from it drives the base with commands of the type it subscribes."""
    port, domain = free_loopback_port(), 6
    mine = _config(tmp_path, f'[zenoh]\nkey_layout = "rmw_zenoh"\ndomain_id = {domain}\n')
    written = tmp_path / f"{distro}.toml"
    connect = ["--connect", f"tcp/127.0.0.1:{port}"]
    with _rmw_base(port, domain, hashes, cmd) as heard:
        status = doctor.main(["--config", str(mine), *connect, "--write", str(written), *LISTEN])
        out = capsys.readouterr().out
        assert status == 1, out  # the config given fails (namespace, camera, cmd_vel) ...
        assert written.exists(), out  # ... and the one written works:
        cfg = load_config(written)
        check_limits(cfg, SPEC)
        assert cfg.namespace == "" and cfg.zenoh.type_hash == hashes
        assert cfg.navigation.cmd_vel == {Twist: "twist", TwistStamped: "twist-stamped"}[cmd]
        assert not cfg.navigation.cmd_wheels and not cfg.sensors.camera
        assert cfg.sensors.mount == "tf" and cfg.navigation.odom_frame == "odom"
        assert cfg.zenoh.connect == (f"tcp/127.0.0.1:{port}",) and cfg.zenoh.domain_id == domain
        assert doctor.main(["--config", str(written), *LISTEN]) == 0, capsys.readouterr().out
        stubs = stub_models(action=SPEC.subgoals.n_grid)
        models = {"hl-lidar": stubs["hl"], "ll": stubs["ll"]}

        def moving() -> bool:
            return any(decode(cmd, p).vx != 0.0 or decode(cmd, p).wz != 0.0 for p in heard[:])

        with (
            open_session(checked_zenoh_config(cfg.zenoh)) as session,
            zenoh_runtime(session, models, SPEC, cfg) as rt,
        ):
            assert wait_until(moving, 10), f"{distro}: no moving {cmd.ROS_TYPE} command"
            assert rt.state() == NavState.NAVIGATING


def test_a_remapped_scan_and_a_compressed_camera_through_the_bridge(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Through the bridge layout: a robot whose lidar publishes on base_scan and whose camera
    only offers image_transport's compressed topic gets a remap and image_transport =
    'compressed'; the TOML printed loads through the config loader and the range checks."""
    ns = f"c{port}"
    mine = _config(tmp_path, f'namespace = "{ns}"\n')
    jpeg = np.frombuffer(b"\xff\xd8\xff\xe0" + bytes(60), np.uint8)
    feeds: dict[str, Callable[[float], bytes]] = {
        f"{ns}/base_scan": lambda t: encode(Scan.for_spec(t, OPEN_ROOM, SPEC, frame_id="laser")),
        f"{ns}/odom": lambda t: encode(Odometry(t, 0.0, 0.0, 0.0)),
        f"{ns}/camera/image_raw/compressed": lambda t: encode(CompressedImage(t, jpeg)),
    }
    with _robot(port) as bridge, _feeding(bridge, feeds):
        static = _latched(bridge, f"{ns}/tf_static", (0.1, 0.0, 2.0), "laser")
        status = doctor.main(["--config", str(mine), "--connect", f"tcp/127.0.0.1:{port}", *LISTEN])
        static.undeclare()
    out = capsys.readouterr().out
    assert status == 1, out  # the config given reads scan and camera/image_raw: not there
    toml = out.split("a runtime config that works for the robot heard:\n", 1)[1]
    assert 'scan = "base_scan"' in toml and 'image = "camera/image_raw/compressed"' in toml
    assert 'image_transport = "compressed"' in toml and 'mount = "tf"' in toml
    assert "tf_static base_link -> laser: (0.100, 0.000, yaw 2.000)" in toml
    assert "NOTE cmd_vel: the type the base subscribes is not visible through" in out
    cfg = load_config(_config(tmp_path, toml))
    check_limits(cfg, SPEC)
    assert cfg.keys().scan == f"{ns}/base_scan" and cfg.sensors.camera
    assert cfg.keys().image == f"{ns}/camera/image_raw/compressed"


def test_a_lidar_with_no_mount_is_a_missing_piece(
    port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A scan in a frame that no tf_static mounts, and no profile or config mount: no config is
    printed or written, and the missing piece is named."""
    ns = f"m{port}"
    mine = _config(tmp_path, f'namespace = "{ns}"\n')
    written = tmp_path / "robot.toml"
    with _robot(port) as bridge, FakeRobot(bridge, ns) as robot:
        robot.scan_fn = lambda t: Scan.for_spec(t, OPEN_ROOM, SPEC, frame_id="laser")
        argv = ["--config", str(mine), "--connect", f"tcp/127.0.0.1:{port}"]
        status = doctor.main([*argv, "--write", str(written), *LISTEN])
    out = capsys.readouterr().out
    assert status == 1 and not written.exists(), out
    assert "MISSING lidar mount: no tf_static base_link -> 'laser' heard" in out
    assert "1 missing piece(s)" in out and "a runtime config that works" not in out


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
    assert doctor.main(["--write", str(REPO / "pyproject.toml")]) == 2  # never over a file
    assert np.isnan(doctor.Seen("x", Scan).rate_hz())

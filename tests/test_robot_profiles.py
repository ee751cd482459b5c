"""The shipped robot profiles (pew_runtime/node/robots/*.toml): each one loads through the real
config loader and the runtime's range checks, a user's --config overrides it key by key,
``pew-nav run --robot`` lists and names them, and the wheel carries them."""

from __future__ import annotations

import fnmatch
import math
import tomllib
from pathlib import Path

import pytest

from pew_runtime.node import robot_profiles
from pew_runtime.node.config import ConfigError, load_config
from pew_runtime.node.config_limits import check_limits
from pew_runtime.node.run_cli import main as run_main
from tests.helpers import REPO

SHIPPED = ("tb3-burger-humble", "tb3-burger-jazzy", "tb3-waffle-jazzy", "tb4-humble", "tb4-jazzy")


def test_the_shipped_profiles_are_listed() -> None:
    assert set(SHIPPED) <= set(robot_profiles.names())


@pytest.mark.parametrize("name", robot_profiles.names())
def test_every_profile_loads_and_validates(name: str) -> None:
    data, expected = robot_profiles.read(name)
    cfg = load_config(None, data)
    check_limits(cfg, cfg.spec())
    assert expected.name == name and expected.description and expected.distro in ("humble", "jazzy")
    assert cfg.navigation.cmd_vel != "off" and not cfg.navigation.cmd_wheels
    # Humble's rmw_zenoh has no type hashes; later distros carry RIHS01
    assert cfg.zenoh.type_hash == ("none" if expected.distro == "humble" else "rihs01")
    assert expected.scan_frame and expected.lidar_mount is not None


def test_the_distros_command_types_and_mounts() -> None:
    def cfg(name: str):
        return load_config(None, robot_profiles.read(name)[0])

    assert cfg("tb3-burger-humble").navigation.cmd_vel == "twist"
    assert cfg("tb3-burger-jazzy").navigation.cmd_vel == "twist-stamped"  # enable_stamped_cmd_vel
    assert cfg("tb4-humble").navigation.cmd_vel == "twist"
    assert cfg("tb4-jazzy").navigation.cmd_vel == "twist-stamped"
    x, y, yaw = robot_profiles.read("tb4-jazzy")[1].lidar_mount
    assert math.isclose(x, -0.04) and y == 0.0 and math.isclose(yaw, math.pi / 2)
    assert robot_profiles.read("tb3-burger-jazzy")[1].lidar_mount == (-0.032, 0.0, 0.0)
    assert robot_profiles.read("tb3-waffle-jazzy")[1].lidar_mount == (-0.064, 0.0, 0.0)
    assert robot_profiles.read("tb3-burger-jazzy")[1].odom_child_frame == "base_footprint"
    assert cfg("tb4-jazzy").topics.image == "oakd/rgb/preview/image_raw"


def test_the_users_config_lies_over_the_profile(tmp_path: Path) -> None:
    mine = tmp_path / "mine.toml"
    mine.write_text(
        'namespace = "robot7"\n[navigation]\ncmd_vel = "twist"\n'
        '[zenoh]\nconnect = ["tcp/127.0.0.1:7000"]\n'
    )
    cfg = load_config(mine, robot_profiles.read("tb4-jazzy")[0])
    assert cfg.namespace == "robot7"
    assert cfg.navigation.cmd_vel == "twist"  # the user's key wins ...
    assert not cfg.navigation.cmd_wheels  # ... and the rest of the profile's table stays
    assert cfg.topics.image == "oakd/rgb/preview/image_raw"
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7000",) and cfg.zenoh.type_hash == "rihs01"
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensors]\nlidar_yw = 1.0\n")
    with pytest.raises(ConfigError, match=r"sensors\.lidar_yw"):
        load_config(bad, robot_profiles.read("tb4-jazzy")[0])


def test_run_lists_and_names_the_profiles(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_main(["--robot", "list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in SHIPPED)
    assert run_main(["--robot", "tb5-kinetic", "--print-config"]) == 2
    err = capsys.readouterr().err
    assert "no robot profile 'tb5-kinetic'" in err and "tb4-jazzy" in err
    assert run_main(["--robot", "tb3-burger-jazzy", "--print-config"]) == 0
    assert 'cmd_vel = "twist-stamped"' in capsys.readouterr().out


def test_unknown_profile_keys_are_refused() -> None:
    with pytest.raises(ConfigError, match="unknown \\[profile\\] key"):
        robot_profiles.parse_expected("x", {"lidar_frame": "laser"})


def test_the_wheel_ships_every_profile() -> None:
    """setuptools' package-data for pew_runtime.node must match every profile file."""
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["pew_runtime.node"]
    node = REPO / "pew_runtime" / "node"
    for path in (node / "robots").glob("*.toml"):
        rel = path.relative_to(node).as_posix()
        assert any(fnmatch.fnmatch(rel, g) for g in globs), f"{rel} is not package data"

"""Robot profiles: the runtime config of a stock robot, shipped as TOML files beside this module
(``pew_runtime/node/robots/<name>.toml``) and chosen with ``pew-nav run --robot NAME``.

A profile is a runtime config (every key ``docs/runtime.md`` lists) plus one ``[profile]``
table that the runtime does not read: what the robot is, where each value comes from, and
what ``pew-nav doctor`` should find on the wire (the lidar's frame and mount, the camera's frame,
the odometry's child frame). The user's ``--config`` file is layered over the profile, key by
key, so it only lists what differs on that robot (its namespace, its zenoh endpoint).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any

from pew_runtime.node.config import ConfigError

PROFILE_TABLE = "profile"


@dataclass(frozen=True)
class Expected:
    """What a profile says the robot publishes, beyond what the runtime's config holds: the
    facts ``pew-nav doctor`` checks on the wire. Empty strings: not stated."""

    name: str
    description: str = ""
    distro: str = ""  # "humble", "jazzy"
    scan_frame: str = ""  # the LaserScan's header.frame_id
    lidar_mount: tuple[float, float, float] | None = None  # base_link -> scan_frame (x, y, yaw)
    camera_frame: str = ""  # the image's header.frame_id
    odom_child_frame: str = ""  # the Odometry's child_frame_id


def names() -> list[str]:
    """Every shipped profile's name, sorted."""
    return sorted(
        p.name.removesuffix(".toml")
        for p in resources.files(__package__).joinpath("robots").iterdir()
        if p.name.endswith(".toml")
    )


def read(name: str) -> tuple[dict[str, Any], Expected]:
    """Profile ``name``: the config table (``[profile]`` taken out) and its expectations.
    Raises :class:`ConfigError` naming the shipped profiles when there is none of that name."""
    known = names()
    if name not in known:
        raise ConfigError(f"no robot profile {name!r}; known: {', '.join(known)}")
    text = resources.files(__package__).joinpath("robots", f"{name}.toml").read_text()
    data = tomllib.loads(text)
    meta = data.pop(PROFILE_TABLE, {})
    return data, parse_expected(name, meta)


def parse_expected(name: str, meta: Mapping[str, Any]) -> Expected:
    """A profile's ``[profile]`` table as :class:`Expected`; an unknown key is refused."""
    known = {"description", "distro", "scan_frame", "lidar_mount", "camera_frame"}
    known |= {"odom_child_frame"}
    unknown = sorted(set(meta) - known)
    if unknown:
        raise ConfigError(f"robot profile {name}: unknown [profile] key(s) {', '.join(unknown)}")
    mount = meta.get("lidar_mount")
    if mount is not None:
        if len(mount) != 3 or not all(
            isinstance(v, int | float) and math.isfinite(v) for v in mount
        ):
            raise ConfigError(f"robot profile {name}: lidar_mount must be [x, y, yaw]")
        mount = (float(mount[0]), float(mount[1]), float(mount[2]))
    strings = {k: str(meta.get(k, "")) for k in known - {"lidar_mount"}}
    return Expected(name=name, lidar_mount=mount, **strings)

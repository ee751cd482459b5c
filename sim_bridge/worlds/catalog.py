"""A world by name, seed, ROS map path or SDF world path: the one lookup every command line and
suite uses.

Names are the splits' (:mod:`sim_bridge.worlds.splits`), seeds go to
:func:`sim_bridge.worlds.generate.generate_world`, a ``.yaml`` path is a ROS ``map_server``
map (:mod:`sim_bridge.worlds.ros_map`) and a ``.world`` or ``.sdf`` path a Gazebo SDF world
(:mod:`sim_bridge.worlds.sdf_world`).
"""

from __future__ import annotations

import os
import re

import numpy as np

from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.generate import generate_world, named_world
from sim_bridge.worlds.ros_map import load_ros_map
from sim_bridge.worlds.sdf_world import is_sdf_path, load_sdf_world
from sim_bridge.worlds.splits import NAMED_WORLDS, TEST_WORLDS


def load_world(name_or_seed: str | int | os.PathLike[str]) -> World:
    """A world by name (``"test-a"``, ``"val-03"``, ``"procgen-test-12"``), seed (``123``,
    ``"123"``, ``"seed-123"``), the path of a ROS ``map_server`` YAML file or the path of a
    Gazebo SDF world (``.world``, ``.sdf``)."""
    if isinstance(name_or_seed, int | np.integer) and not isinstance(name_or_seed, bool):
        return generate_world(int(name_or_seed))
    text = os.fspath(name_or_seed)
    if text in NAMED_WORLDS:
        return named_world(text)
    match = re.fullmatch(r"(?:seed-)?(\d+)", text.strip())
    if match:
        return generate_world(int(match.group(1)))
    if text.lower().endswith((".yaml", ".yml")):
        return load_ros_map(text)
    if is_sdf_path(text):
        return load_sdf_world(text)
    raise ValueError(
        f"unknown world {text!r}: expected a named world ({', '.join(TEST_WORLDS)}, val-NN, "
        "procgen-test-NN, val-scan-NN, scan-test-NN), a non-negative integer seed, or the path "
        "of a ROS map .yaml or a Gazebo SDF .world/.sdf"
    )

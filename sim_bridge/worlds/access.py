"""Which worlds a network client may ask the sim bridge for (``sim/reset``'s ``world``).

A reset's ``world`` comes from the network, so it must not make the bridge read any YAML or SDF
file on the machine (or the image file that YAML names), and no error reply may tell whether a file
exists or quote its contents. A network request may name:

* a named world (``test-a``, ``val-03``, ``procgen-test-12``; the val and procgen-test suites
  too, which ``pew-nav eval --through-runtime --worlds val`` needs) or a seed (``123``,
  ``"seed-123"``);
* a ROS map file (``.yaml``, ``.yml``) or a Gazebo SDF world (``.world``, ``.sdf``) inside one
  of the directories the bridge was started with (``pew-nav sim --maps DIR``, repeatable), by
  its name relative to such a directory or by a path that resolves inside one; the image a
  map's YAML names must resolve inside one too (an SDF world reads no other file).

Anything else is refused with one message that is the same whether or not the file exists, and
no reply ever carries a file's contents: a map that cannot be loaded is reported to the client
as "could not be loaded" only, with the details on the bridge's own stderr. The operator's
``--world PATH`` on the command line is the operator's choice and is not restricted.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from pathlib import Path

from pew_runtime.cli.files import read_user_text
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.ros_map import load_ros_map, parse_map_yaml
from sim_bridge.worlds.sdf_world import SDF_SUFFIXES, is_sdf_path, load_sdf_world
from sim_bridge.worlds.splits import NAMED_WORLDS, TEST_WORLDS

# Every suffix of a world file a name may carry: ROS maps' and SDF worlds'.
MAP_SUFFIXES = (".yaml", ".yml", *SDF_SUFFIXES)


class WorldAccessError(ValueError):
    """A world a client may not have, or that cannot be loaded; the text is safe to send."""


def _within(path: Path, roots: Sequence[Path]) -> bool:
    resolved = path.resolve()
    return any(resolved.is_relative_to(root) for root in roots)


def _find_map(name: str, roots: Sequence[Path]) -> Path | None:
    """The map file ``name`` names inside ``roots`` (links resolved), or None."""
    candidate = Path(name)
    tries = [candidate] if candidate.is_absolute() else [root / candidate for root in roots]
    for path in tries:
        if _within(path, roots) and path.resolve().is_file():
            return path.resolve()
    return None


def network_world(value: str | int, maps: Sequence[str | Path]) -> World:
    """The world a reset request names, if a client may have it (else WorldAccessError)."""
    if isinstance(value, int):
        return load_world(value)
    text = value.strip()
    # Named worlds (test-a, val-03, procgen-test-12) and seeds are generated, never read.
    if text in NAMED_WORLDS or re.fullmatch(r"(?:seed-)?\d+", text):
        return load_world(text)
    served = "the bridge serves no map files (start it with --maps DIR)"
    if not text.lower().endswith(MAP_SUFFIXES):
        raise WorldAccessError(
            f"unknown world {text!r}: expected a named world ({', '.join(TEST_WORLDS)}, "
            "val-NN, procgen-test-NN), a seed, or "
            + ("a map file in the bridge's --maps directories" if maps else served)
        )
    if not maps:
        raise WorldAccessError(f"map {text!r} refused: {served}")
    roots = [Path(d).resolve() for d in maps]
    path = _find_map(text, roots)
    refused = f"map {text!r} is not a map file in the bridge's --maps directories"
    if path is None:  # the same words whether the file exists elsewhere or not at all
        raise WorldAccessError(refused)
    try:
        if is_sdf_path(path):
            return load_sdf_world(path)
        cfg = parse_map_yaml(read_user_text(path), path)
        image = Path(str(cfg["image"]))
        image = image if image.is_absolute() else path.parent / image
        if not _within(image, roots):
            print(f"pew-nav sim: map {path} names an image outside --maps", file=sys.stderr)
            raise WorldAccessError(refused)
        return load_ros_map(path)
    except WorldAccessError:
        raise
    except Exception as exc:  # malformed file, unreadable image: details stay on this machine
        print(f"pew-nav sim: map {path} could not be loaded: {exc}", file=sys.stderr)
        raise WorldAccessError(f"map {text!r} could not be loaded") from None

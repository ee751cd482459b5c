"""Issue 12, defect 6: the sim bridge opens only the map files its operator allowed.

A ``sim/reset`` naming a YAML path used to make the bridge read any file on the machine, and its
error reply said whether the file existed and quoted its first line. Now a request may name a
test world, a seed, or a map inside a ``--maps`` directory; everything else gets one refusal
that is the same for an existing and a missing file and never carries file contents.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from pew_runtime.wire.transport import (
    check_network_rule,
    free_loopback_port,
    peer_connect,
    zenoh_config,
)
from sim_bridge.bridge import protocol as ep
from sim_bridge.bridge.cli import main as sim_main
from sim_bridge.bridge.config import BridgeConfig
from sim_bridge.bridge.node import Bridge
from sim_bridge.worlds.access import WorldAccessError, network_world
from sim_bridge.worlds.floorplan import Box, World

pytestmark = pytest.mark.timeout(120)

SECRET = "s3cr3t-token-do-not-leak"


def write_map(directory: Path, name: str = "flat", image: str | None = None) -> Path:
    """A 4 x 3 m ROS map (walled, free inside) as map_server writes it."""
    directory.mkdir(parents=True, exist_ok=True)
    rows, cols = 30, 40
    grey = np.full((rows, cols), 254, np.uint8)
    grey[[0, -1], :] = grey[:, [0, -1]] = 0
    pgm = directory / f"{name}.pgm"
    pgm.write_bytes(b"P5\n%d %d\n255\n" % (cols, rows) + grey.tobytes())
    path = directory / f"{name}.yaml"
    path.write_text(
        f"image: {image or pgm.name}\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    return path


@pytest.fixture()
def dirs(tmp_path: Path) -> tuple[Path, Path]:
    """(a --maps directory with one good map, a directory outside it with a secret map)."""
    maps, outside = tmp_path / "maps", tmp_path / "elsewhere"
    write_map(maps)
    secret = outside / "secret.yaml"
    outside.mkdir()
    secret.write_text(f"{SECRET}: 1\nimage: x.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    (outside / "real.pgm").write_bytes(f"P5 {SECRET}".encode())
    return maps, outside


def refusal(value: str, maps: list[Path]) -> str:
    with pytest.raises(WorldAccessError) as info:
        network_world(value, maps)
    return str(info.value)


def test_only_test_worlds_seeds_and_maps_inside_maps_dirs_load(dirs: tuple[Path, Path]) -> None:
    maps, outside = dirs
    assert network_world("flat.yaml", [maps]).name == "flat"  # by name in a --maps directory
    assert network_world(str(maps / "flat.yaml"), [maps]).name == "flat"  # by a path inside
    assert network_world(7, [maps]).seed == 7 and network_world("seed-7", []).seed == 7
    assert network_world("test-a", []).name == "test-a"
    # the suites' members too: through-runtime evaluation selects on val
    assert network_world("val-01", []).name == "val-01"
    assert network_world("procgen-test-03", []).name == "procgen-test-03"
    # Outside --maps: the same words for an existing secret and for nothing at all.
    exists = refusal(str(outside / "secret.yaml"), [maps])
    missing = refusal(str(outside / "nothing.yaml"), [maps])
    assert exists.replace("secret", "X") == missing.replace("nothing", "X")
    assert "not a map file in the bridge's --maps directories" in exists
    for attempt in ("../elsewhere/secret.yaml", f"{maps}/../elsewhere/secret.yaml"):
        assert "not a map file" in refusal(attempt, [maps])
    assert "serves no map files" in refusal(str(maps / "flat.yaml"), [])  # no --maps, no files
    assert "unknown world" in refusal("/etc/passwd", [maps])
    for message in (exists, missing):
        assert SECRET not in message


def test_links_and_images_may_not_lead_out_of_the_maps_dirs(dirs: tuple[Path, Path]) -> None:
    maps, outside = dirs
    os.symlink(outside / "secret.yaml", maps / "link.yaml")
    assert "not a map file" in refusal("link.yaml", [maps])
    write_map(maps, "sneaky", image=str(outside / "real.pgm"))  # a good YAML, a foreign image
    assert "not a map file" in refusal("sneaky.yaml", [maps])
    (maps / "broken.yaml").write_text(f"{SECRET} without a colon\n")
    message = refusal("broken.yaml", [maps])
    assert message == "map 'broken.yaml' could not be loaded" and SECRET not in message


@contextmanager
def bridge_with_maps(maps: Path) -> Iterator[tuple[Bridge, zenoh.Session]]:
    walls = (Box(2.5, 0.05, 2.5, 0.05), Box(2.5, 2.95, 2.5, 0.05))
    port = free_loopback_port()
    config = BridgeConfig(
        world=World("room", None, (5.0, 3.0), walls),
        port=port,
        lockstep=True,
        lockstep_timeout_s=0.2,
        maps=(str(maps),),
    )
    conf = zenoh_config(connect=peer_connect(port))
    assert check_network_rule(conf) == []
    with Bridge(config) as bridge:
        bridge.start()
        with zenoh.open(conf) as session:
            yield bridge, session


def test_a_reset_naming_a_path_outside_maps_is_refused_without_echoing_content(
    dirs: tuple[Path, Path],
) -> None:
    maps, outside = dirs
    with bridge_with_maps(maps) as (bridge, session):
        replies = []
        for name in ("secret.yaml", "nothing.yaml"):
            body = ep.ResetRequest(world=str(outside / name)).to_json()
            with pytest.raises(ep.EpisodeQueryError) as info:
                ep.query(session, ep.sim_keys().reset, body, timeout_s=20.0)
            replies.append(str(info.value).replace(name, "X"))
            assert SECRET not in str(info.value)
        assert replies[0] == replies[1]  # existence is not told either
        assert bridge.world.name == "room" and ep.episode_status(session).episode == 0
        # A map inside --maps loads, by name.
        reply = ep.reset_episode(session, ep.ResetRequest(world="flat.yaml", goal=(3.0, 1.5)))
        assert reply.world == "flat" and bridge.world.name == "flat"


def test_cli_refuses_a_maps_argument_that_is_not_a_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = sim_main(["--world", "test-a", "--maps", str(tmp_path / "nope"), "--port", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--maps" in err[0] and "not a directory" in err[0]

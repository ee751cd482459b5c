"""ROS map_server maps done right: PyYAML (block lists, flow maps, booleans), the map's origin
(and yaw) applied to what pew-nav shows and takes, pictures cropped to the known area, modes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import BLOCK_YAML, bordered_map, write_map

from sim_bridge.bridge import cli as bridge_cli
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.cli import main as world_main
from sim_bridge.worlds.draw import describe, plot_world, view_box
from sim_bridge.worlds.floorplan import rasterize
from sim_bridge.worlds.ros_map import load_ros_map, map_from_world, world_from_map


def test_pyyaml_reads_block_lists_flow_maps_and_booleans(tmp_path: Path) -> None:
    block = load_ros_map(write_map(tmp_path, BLOCK_YAML))
    flow = load_ros_map(
        write_map(
            tmp_path,
            "{image: room.pgm, resolution: 0.1, origin: [-3.0, 2.5, 0.0], negate: 0,"
            " occupied_thresh: 0.65, free_thresh: 0.196}\n",
        )
    )
    assert block.meta["ros_origin"] == flow.meta["ros_origin"] == [-3.0, 2.5, 0.0]
    assert block.meta["negate"] is False and block.boxes == flow.boxes
    assert np.array_equal(rasterize(block, 0.1).occupied, (bordered_map() != 254)[::-1])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("image: room.pgm\nresolution: 0.1\norigin: [0, 0\n", "not valid YAML"),
        ("- image\n- room.pgm\n", "must be a mapping"),
        ("image: room.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "resolution must be a number > 0"),
        ("image: room.pgm\nresolution: 0.1\norigin: [0]\n", "origin must be"),
        ("image: room.pgm\nresolution: 0.1\norigin: [0, 0]\nnegate: 2\n", "negate must be"),
        ("image: room.pgm\nresolution: 0.1\norigin: [0, 0]\nmode: raw\n", "'raw' maps hold"),
        (
            "image: room.pgm\nresolution: 0.1\norigin: [0, 0]\nfree_thresh: 0.9\n",
            "free_thresh < occupied_thresh",
        ),
        ("image: gone.pgm\nresolution: 0.1\norigin: [0, 0]\n", "cannot read its image"),
    ],
)
def test_bad_map_yaml_gets_one_clear_line(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_ros_map(write_map(tmp_path, text))


def test_scale_mode_keeps_graded_cells_unknown(tmp_path: Path) -> None:
    image = bordered_map()
    image[20:25, 20:25] = 128  # p_occupied 0.5: between the thresholds
    trinary = load_ros_map(write_map(tmp_path, BLOCK_YAML, image))
    scale = load_ros_map(write_map(tmp_path, BLOCK_YAML.replace("trinary", "scale"), image))
    assert scale.meta["mode"] == "scale" and describe(scale)["map_frame"]["mode"] == "scale"
    assert scale.boxes == trinary.boxes  # graded occupancy has no box: unknown, not driven
    assert any(b.kind == "unknown" and b.cx == pytest.approx(2.25) for b in scale.boxes)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_origin_and_yaw_give_map_frame_points_pictures_and_json(tmp_path: Path, yaw: float) -> None:
    text = BLOCK_YAML.replace("  - 0.0\n", f"  - {yaw}\n")
    world = load_ros_map(write_map(tmp_path, text))
    # World (0, 0) is the image's lower-left pixel corner: the map origin.
    np.testing.assert_allclose(map_from_world(world, [0.0, 0.0]), [-3.0, 2.5])
    c, s = math.cos(yaw), math.sin(yaw)
    np.testing.assert_allclose(map_from_world(world, [1.0, 0.0]), [-3.0 + c, 2.5 + s])
    pose = np.array([[1.5, 2.0, 0.3], [4.0, 1.0, -3.0]])
    back = world_from_map(world, map_from_world(world, pose))
    np.testing.assert_allclose(back, pose, atol=1e-12)
    assert map_from_world(world, [0.0, 0.0, 0.0])[2] == pytest.approx(yaw)
    # The known area: image cols 10..49, rows 10..39 of 50 -> world x [1, 5], y [1, 4].
    assert world.meta["known_box"] == [1.0, 1.0, 5.0, 4.0]
    corners = map_from_world(world, [[1, 1], [5, 1], [5, 4], [1, 4]])
    x0, y0, x1, y1 = view_box(world)
    assert (x0, y0) == pytest.approx(corners.min(axis=0)) and (x1, y1) == pytest.approx(
        corners.max(axis=0)
    )
    info = describe(world)
    assert info["map_frame"]["origin"] == [-3.0, 2.5, yaw]
    assert info["map_frame"]["known_box"] == pytest.approx([x0, y0, x1, y1], abs=1e-6)
    # Pictures: limits cropped to the known area in map coordinates; a trajectory given in the
    # world frame lands on its map-frame coordinates.
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    traj = np.array([[2.0, 2.0], [3.0, 2.5]])
    plot_world(world, ax, trajectories=[(traj, "path")], points=[(2.0, 2.0, "start")])
    assert ax.get_xlim() == pytest.approx((x0 - 0.2, x1 + 0.2))
    assert ax.get_ylim() == pytest.approx((y0 - 0.2, y1 + 0.2))
    assert "map frame" in ax.get_xlabel()
    line = next(line for line in ax.get_lines() if line.get_label() == "path")
    drawn = line.get_transform().transform(traj)
    np.testing.assert_allclose(drawn, ax.transData.transform(map_from_world(world, traj)))


def test_generated_worlds_are_their_own_map_frame() -> None:
    world = load_world("test-a")
    pose = np.array([1.0, 2.0, 0.5])
    assert np.array_equal(map_from_world(world, pose), pose)
    assert view_box(world) == (0.0, 0.0, *world.size_m)
    assert "map_frame" not in describe(world)


def test_world_show_json_and_png_for_a_map(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = write_map(tmp_path, BLOCK_YAML.replace("  - 0.0\n", "  - 0.5\n"))
    png = tmp_path / "room.png"
    assert world_main(["show", str(path), "--json", "--png", str(png)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["map_frame"]["origin"] == [-3.0, 2.5, 0.5] and png.stat().st_size > 1000


def test_sim_start_and_goal_are_read_in_the_map_frame(tmp_path: Path) -> None:
    path = write_map(tmp_path, BLOCK_YAML.replace("  - 0.0\n", "  - 0.5\n"))
    world = load_ros_map(path)
    start_map = map_from_world(world, [2.0, 2.0, 0.1])
    goal_map = map_from_world(world, [4.0, 3.0])
    argv = [
        "--world",
        str(path),
        "--start=" + ",".join(f"{v:.12f}" for v in start_map),  # "=": x may be negative
        "--goal=" + ",".join(f"{v:.12f}" for v in goal_map),
    ]
    cfg = bridge_cli._config(bridge_cli._parser().parse_args(argv))
    np.testing.assert_allclose(cfg.start, [2.0, 2.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(cfg.goal, [4.0, 3.0], atol=1e-9)

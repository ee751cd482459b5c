"""Gazebo SDF world files as worlds: static models' box, cylinder and sphere collisions with
their poses composed through nested models, links and collisions, ``<state>`` poses, the
robot's height band, refusals (dynamic models, meshes, includes, DOCTYPE, size), the SDF frame
in pictures and commands, and the bridge's ``--maps`` rule."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.bridge import cli as bridge_cli
from sim_bridge.worlds import sdf_world
from sim_bridge.worlds.access import WorldAccessError, network_world
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.cli import main as world_main
from sim_bridge.worlds.floorplan import rasterize
from sim_bridge.worlds.ros_map import map_from_world, world_from_map
from sim_bridge.worlds.sdf_world import SdfWorldError, load_sdf_world
from training.envs.episodes import build_episode_set, world_identity

HEAD = '<?xml version="1.0"?>\n<sdf version="1.7"><world name="default">\n'
TAIL = "</world></sdf>\n"
GROUND = """<include><uri>model://ground_plane</uri></include>
<include><uri>model://sun</uri></include>
<model name="ground"><static>true</static><link name="l"><collision name="c">
  <geometry><plane><normal>0 0 1</normal><size>100 100</size></plane></geometry>
</collision></link></model>
"""

# A static model at (2, 1) turned 90 degrees holding a nested model whose link and collision
# poses add up: box at model (2, 1, yaw pi/2) * nested (1, 0, yaw 0.2) * link (0, 0.5)
# * collision (0, 0, 0.3, yaw 0.1).
NESTED = """<model name="outer"><static>true</static><pose>2 1 0 0 0 1.5707963267948966</pose>
  <model name="inner"><pose>1 0 0 0 0 0.2</pose>
    <link name="base"><pose>0 0.5 0 0 0 0</pose>
      <collision name="block"><pose>0 0 0.3 0 0 0.1</pose>
        <geometry><box><size>0.8 0.4 0.6</size></box></geometry></collision>
    </link>
  </model>
  <link name="post"><pose>-1 -1 0 0 0 0</pose>
    <collision name="c"><pose>0 0 0.5 0 0 0</pose>
      <geometry><cylinder><radius>0.075</radius><length>1.0</length></cylinder></geometry>
    </collision>
  </link>
</model>
<model name="ball"><static>1</static><pose>-3 2 0.2 0 0 0</pose>
  <link name="l"><collision name="c"><geometry><sphere><radius>0.25</radius></sphere></geometry>
  </collision></link>
</model>
"""


def _write(tmp_path: Path, body: str, name: str = "yard.world", head: str = HEAD) -> Path:
    path = tmp_path / name
    path.write_text(head + body + TAIL)
    return path


def _box(world, kind: str):
    (box,) = [b for b in world.boxes if b.kind == kind]
    return box


def _sdf_xy(world, box) -> np.ndarray:
    return map_from_world(world, [box.cx, box.cy])


def test_nested_poses_compose_for_box_cylinder_and_sphere(tmp_path: Path) -> None:
    world = load_world(_write(tmp_path, GROUND + NESTED))
    assert world.meta["source"] == "sdf" and world.name == "yard"  # the file's, not "default"
    assert world.meta["sdf_world_name"] == "default"
    # The box: outer (2, 1, pi/2) then inner (1, 0) lands at (2, 2), yaw pi/2 + 0.2; the link's
    # (0, 0.5) turned by that yaw moves it by 0.5 * (-sin, cos) of it.
    yaw_inner = math.pi / 2 + 0.2
    expect_x = 2.0 + 0.0 - 0.5 * math.sin(yaw_inner)
    expect_y = 1.0 + 1.0 + 0.5 * math.cos(yaw_inner)
    box = _box(world, "box")
    np.testing.assert_allclose(_sdf_xy(world, box), [expect_x, expect_y], atol=1e-9)
    assert (box.hx, box.hy) == pytest.approx((0.4, 0.2))
    assert box.yaw == pytest.approx(yaw_inner + 0.1)
    assert box.height == pytest.approx(0.6)  # centre 0.3 + half height 0.3
    # The cylinder: outer (2, 1, pi/2) * link (-1, -1) = (3, 0); a 0.15 m square, 1 m tall.
    cyl = _box(world, "cylinder")
    np.testing.assert_allclose(_sdf_xy(world, cyl), [3.0, 0.0], atol=1e-9)
    assert (cyl.hx, cyl.hy, cyl.height) == pytest.approx((0.075, 0.075, 1.0))
    # The sphere: centre 0.2 m up, inside the band: its full 0.25 m radius.
    ball = _box(world, "sphere")
    np.testing.assert_allclose(_sdf_xy(world, ball), [-3.0, 2.0], atol=1e-9)
    assert (ball.hx, ball.hy) == pytest.approx((0.25, 0.25))
    # The exact shapes stay in meta, in the SDF frame.
    shapes = {s["shape"]: s for s in world.meta["sdf_shapes"]}
    assert shapes["cylinder"]["radius"] == 0.075 and shapes["cylinder"]["axis"] == "vertical"
    assert shapes["box"]["name"] == "outer::inner::base::block"
    assert world.meta["ignored"]["planes"] == 1
    # Four enclosing walls; the plan is the obstacles' extent grown by the margin and the wall.
    assert sum(b.kind == "wall" for b in world.boxes) == 4
    x0, y0, _ = world.meta["sdf_origin"]
    assert x0 == pytest.approx(-3.25 - sdf_world.MARGIN_M - sdf_world.WALL_THICKNESS_M)
    assert y0 == pytest.approx(-0.075 - sdf_world.MARGIN_M - sdf_world.WALL_THICKNESS_M)
    grid = rasterize(world, 0.05)
    # The outside is a wall on every side, with no free strip of cells past it.
    for edge in (grid.occupied[0], grid.occupied[-1], grid.occupied[:, 0], grid.occupied[:, -1]):
        assert edge.all()
    np.testing.assert_allclose(world_from_map(world, [3.0, 0.0]), [cyl.cx, cyl.cy], atol=1e-9)


def test_a_cylinder_on_its_side_is_its_rectangle(tmp_path: Path) -> None:
    body = """<model name="log"><static>true</static><pose>0 0 0.1 1.5707963267948966 0 0.3</pose>
      <link name="l"><collision name="c"><geometry>
        <cylinder><radius>0.1</radius><length>2.0</length></cylinder></geometry></collision>
      </link></model>"""
    world = load_world(_write(tmp_path, body))
    log = _box(world, "cylinder")
    assert (log.hx, log.hy) == pytest.approx((1.0, 0.1))
    # Roll pi/2 lays the axis along -y of the yawed frame: yaw 0.3 - pi/2 (mod pi).
    assert math.remainder(log.yaw - (0.3 - math.pi / 2), math.pi) == pytest.approx(0, abs=1e-9)


def test_state_poses_override_model_poses(tmp_path: Path) -> None:
    state = """<state world_name="default"><sim_time>10 0</sim_time>
      <model name="ball"><pose>5 -4 0.2 0 0 0</pose><scale>1 1 1</scale></model></state>"""
    world = load_world(_write(tmp_path, NESTED + state))
    np.testing.assert_allclose(_sdf_xy(world, _box(world, "sphere")), [5.0, -4.0], atol=1e-9)
    # A model the state does not name keeps its own pose.
    np.testing.assert_allclose(_sdf_xy(world, _box(world, "cylinder")), [3.0, 0.0], atol=1e-9)


def test_only_the_robots_height_band_counts(tmp_path: Path) -> None:
    top = sdf_world.ROBOT_HEIGHT
    body = f"""
    <model name="shelf"><static>true</static><pose>0 0 {top + 0.5} 0 0 0</pose><link name="l">
      <collision name="c"><geometry><box><size>1 1 0.2</size></box></geometry></collision>
    </link></model>
    <model name="buried"><static>true</static><pose>3 0 -0.5 0 0 0</pose><link name="l">
      <collision name="c"><geometry><box><size>1 1 0.2</size></box></geometry></collision>
    </link></model>
    <model name="ball"><static>true</static><pose>0 3 {top + 0.1} 0 0 0</pose><link name="l">
      <collision name="c"><geometry><sphere><radius>0.2</radius></sphere></geometry></collision>
    </link></model>
    <model name="post"><static>true</static><pose>6 6 0.5 0 0 0</pose><link name="l">
      <collision name="c"><geometry><box><size>0.2 0.2 1</size></box></geometry></collision>
    </link></model>"""
    world = load_world(_write(tmp_path, body))
    kinds = sorted(b.kind for b in world.boxes if b.kind != "wall")
    assert kinds == ["box", "sphere"] and world.meta["ignored"]["above_or_below_band"] == 2
    # The ball's centre is 0.1 m above the band: its footprint is the circle the band's top cuts.
    ball = _box(world, "sphere")
    assert ball.hx == pytest.approx(math.sqrt(0.2**2 - 0.1**2))


def test_a_model_that_is_not_static_is_refused_and_kinematic_links_are_static(
    tmp_path: Path,
) -> None:
    crate = """<model name="crate"><pose>1 1 0.5 0 0 0</pose><link name="l">{kin}
      <collision name="c"><geometry><box><size>1 1 1</size></box></geometry></collision>
    </link></model>"""
    with pytest.raises(SdfWorldError, match=r"not static: 'crate'.*<static>true</static>"):
        load_world(_write(tmp_path, crate.format(kin="")))
    kinematic = crate.format(kin="<kinematic>true</kinematic>")
    assert _box(load_world(_write(tmp_path, kinematic)), "box").hx == pytest.approx(0.5)


def test_meshes_and_includes_are_one_error_naming_them(tmp_path: Path) -> None:
    body = (
        GROUND
        + NESTED
        + """<include><uri>model://bookshelf</uri></include>
    <model name="statue"><static>true</static><link name="l"><collision name="c"><geometry>
      <mesh><uri>model://statue/meshes/statue.dae</uri></mesh></geometry></collision>
    </link></model>"""
    )
    with pytest.raises(SdfWorldError) as err:
        load_world(_write(tmp_path, body))
    text = str(err.value)
    assert "model://bookshelf" in text and "<mesh> geometry in collision 'statue::l::c'" in text
    assert "ground_plane" not in text


@pytest.mark.parametrize(
    "head",
    [
        '<?xml version="1.0"?>\n<!DOCTYPE sdf [<!ENTITY a "aaaaaaaaaa">]>\n'
        '<sdf version="1.7"><world name="yard">\n',
        '<?xml version="1.0"?>\n<!ENTITY a "x">\n<sdf version="1.7"><world name="yard">\n',
    ],
)
def test_doctype_and_entities_are_refused_before_parsing(tmp_path: Path, head: str) -> None:
    with pytest.raises(SdfWorldError, match="DOCTYPE and entity declarations"):
        load_world(_write(tmp_path, NESTED, head=head))


def test_an_oversize_file_and_a_directory_are_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _write(tmp_path, NESTED)
    monkeypatch.setattr(sdf_world, "MAX_SDF_BYTES", path.stat().st_size - 1)
    with pytest.raises(SdfWorldError, match=r"more than the .* allowed"):
        load_world(path)
    (tmp_path / "dir.world").mkdir()
    with pytest.raises(SdfWorldError, match="not a regular file"):
        load_world(tmp_path / "dir.world")


def test_too_many_collisions_and_foreign_frames_are_clear_errors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sdf_world, "MAX_COLLISIONS", 2)
    with pytest.raises(SdfWorldError, match="more than 2 collisions"):
        load_world(_write(tmp_path, NESTED))
    monkeypatch.undo()
    other = NESTED.replace(
        "<pose>-1 -1 0 0 0 0</pose>", "<pose relative_to='ball'>0 0 0 0 0 0</pose>"
    )
    with pytest.raises(SdfWorldError, match=r"relative_to='ball'.*parent \('outer'\)"):
        load_world(_write(tmp_path, other))
    with pytest.raises(SdfWorldError, match=r"SDF version 1\.4 is not supported"):
        load_world(_write(tmp_path, NESTED, head='<sdf version="1.4"><world name="w">'))


def test_world_show_json_and_png(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = _write(tmp_path, GROUND + NESTED, name="yard.sdf")
    png = tmp_path / "yard.png"
    assert world_main(["show", str(path), "--json", "--png", str(png)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["obstacles_by_kind"] == {"box": 1, "cylinder": 1, "sphere": 1}
    assert info["map_frame"]["origin"][:2] == pytest.approx(load_world(path).meta["sdf_origin"][:2])
    assert png.stat().st_size > 1000
    assert world_main(["show", str(_write(tmp_path, "<include><uri>x</uri></include>"))]) == 1
    assert "<include> x in world 'default'" in capsys.readouterr().err


def test_sim_takes_start_and_goal_in_the_sdf_frame(tmp_path: Path) -> None:
    path = _write(tmp_path, NESTED)
    world = load_sdf_world(path)
    argv = ["--world", str(path), "--start=0,-1,0.5", "--goal=1,3"]
    cfg = bridge_cli._config(bridge_cli._parser().parse_args(argv))
    np.testing.assert_allclose(cfg.start, world_from_map(world, [0.0, -1.0, 0.5]), atol=1e-9)
    np.testing.assert_allclose(cfg.goal, world_from_map(world, [1.0, 3.0]), atol=1e-9)


def test_identity_is_the_files_hash_and_a_reset_may_name_only_worlds_in_maps(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    maps, elsewhere = tmp_path / "maps", tmp_path / "elsewhere"
    maps.mkdir()
    elsewhere.mkdir()
    served = _write(maps, NESTED)
    outside = _write(elsewhere, NESTED)
    assert world_identity(load_world(served)) == world_identity(load_world(outside))
    assert world_identity(load_world(served)).startswith("sdf:")
    # pew-nav eval --worlds W.world: episodes drawn on the plan's free floor.
    eps = build_episode_set([str(served)], [(1.0, 3.0)], 3, 0, DEFAULT_SPEC)
    world, cell = eps.worlds[0], eps.cells[(0, 0)]
    assert len(cell) == 3 and world.meta["source"] == "sdf"
    for ep in cell:
        assert all(0 < v < size for v, size in zip(ep.start[:2], world.size_m, strict=True))
        assert 1.0 <= ep.geodesic
    assert network_world("yard.world", [maps]).meta["source"] == "sdf"
    for value, maps_dirs in ((str(outside), [maps]), ("yard.world", [])):
        with pytest.raises(WorldAccessError):
            network_world(value, maps_dirs)
    broken = _write(maps, "<include><uri>model://secret</uri></include>", name="bad.world")
    with pytest.raises(WorldAccessError, match="could not be loaded") as err:
        network_world(broken.name, [maps])
    assert "secret" not in str(err.value) and "secret" in capsys.readouterr().err

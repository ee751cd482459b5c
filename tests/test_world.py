"""Worlds: determinism, sizes of the named test worlds, reachability, geodesics, the start/goal
sampler, the ROS map loader, drawing and the ``pew-nav world`` CLI."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import write_pgm

from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.cli import main
from sim_bridge.worlds.draw import describe, draw_world
from sim_bridge.worlds.floorplan import Box, World, rasterize
from sim_bridge.worlds.generate import AREA_RANGE, generate_world, named_world
from sim_bridge.worlds.geometry import COLORS
from sim_bridge.worlds.reachability import (
    ROBOT_RADIUS,
    WorldMap,
    area_m2,
    free_space,
    geodesic_distance,
    plan_raster,
    sample_start_goal,
)
from sim_bridge.worlds.ros_map import load_ros_map, merge_cells
from sim_bridge.worlds.splits import TEST_WORLDS, TRAIN_SEEDS

RANDOM_SEEDS = [int(s) for s in np.random.default_rng(7).integers(1000, 1_000_000, 20)]
BANDS = [(2.0, 5.0), (5.0, 8.0), (8.0, 10.0)]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _walled_room(width: float, height: float, extra: tuple[Box, ...] = ()) -> World:
    """A bare rectangle of 0.1 m outer walls plus ``extra`` boxes."""
    t = 0.1
    walls = (
        Box(width / 2, t / 2, width / 2, t / 2, height=2.5),
        Box(width / 2, height - t / 2, width / 2, t / 2, height=2.5),
        Box(t / 2, height / 2, t / 2, height / 2, height=2.5),
        Box(width - t / 2, height / 2, t / 2, height / 2, height=2.5),
    )
    return World("hand-made", None, (width, height), walls + extra)


# ----------------------------------------------------------------------------------- generation


@pytest.mark.parametrize("seed", [0, 1000, 123_456, 2**40])
def test_same_seed_gives_identical_json(seed: int) -> None:
    assert generate_world(seed).to_json() == generate_world(seed).to_json()


def test_json_is_identical_in_a_fresh_process() -> None:
    here = hashlib.sha256(generate_world(4242).to_json().encode()).hexdigest()
    code = (
        "import hashlib; from sim_bridge.worlds.generate import generate_world; "
        "print(hashlib.sha256(generate_world(4242).to_json().encode()).hexdigest())"
    )
    there = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    ).stdout.strip()
    assert here == there


def test_different_seeds_differ() -> None:
    assert len({generate_world(s).to_json() for s in (1000, 1001, 1002)}) == 3


def test_json_round_trip() -> None:
    world = generate_world(1000)
    assert World.from_dict(json.loads(world.to_json())).to_json() == world.to_json()


def test_bad_generation_arguments() -> None:
    with pytest.raises(ValueError, match="non-negative"):
        generate_world(-1)
    with pytest.raises(ValueError, match="rooms"):
        generate_world(1000, rooms=0)


def test_explicit_rooms_and_area() -> None:
    world = generate_world(5000, target_area=100.0, rooms=6)
    assert len(world.rooms) == 6
    assert area_m2(world) == pytest.approx(100.0, rel=0.08)


@pytest.mark.parametrize("name", sorted(TEST_WORLDS))
def test_named_test_worlds_match_their_scenes(name: str) -> None:
    spec = TEST_WORLDS[name]
    world = load_world(name)
    assert world.name == name
    assert world.seed == spec.seed and spec.seed not in TRAIN_SEEDS
    assert len(world.rooms) == spec.rooms
    assert area_m2(world) == pytest.approx(spec.area_m2, rel=0.15)
    assert WorldMap(world).n_components == 1


def test_load_world_accepts_names_seeds_and_rejects_junk() -> None:
    expected = generate_world(123).to_json()
    assert {load_world(v).to_json() for v in (123, "123", "seed-123")} == {expected}
    assert load_world("test-b").to_json() == named_world("test-b").to_json()
    with pytest.raises(ValueError, match="unknown world 'nowhere'"):
        load_world("nowhere")


@pytest.fixture(scope="module")
def random_maps() -> dict[int, WorldMap]:
    return {seed: WorldMap(generate_world(seed)) for seed in RANDOM_SEEDS}


@pytest.mark.parametrize("seed", RANDOM_SEEDS)
def test_random_homes_are_sized_connected_and_fill_every_band(
    seed: int, random_maps: dict[int, WorldMap]
) -> None:
    wmap = random_maps[seed]
    world = wmap.world
    assert world is not None
    assert AREA_RANGE[0] <= area_m2(world) <= AREA_RANGE[1]
    assert 4 <= len(world.rooms) <= 9
    assert wmap.n_components == 1  # every free cell reachable from every other
    for room in world.rooms:  # ... and every room has floor the robot can stand on
        r0, r1 = (round(v / wmap.resolution) for v in (room.y0, room.y1))
        c0, c1 = (round(v / wmap.resolution) for v in (room.x0, room.x1))
        assert wmap.free[r0:r1, c0:c1].any(), room.name
    for box in world.boxes:
        assert box.color == COLORS[box.kind]
    rng = np.random.default_rng(seed)
    for lo, hi in BANDS:
        for task in sample_start_goal(wmap, rng, (lo, hi), n=3):
            assert lo <= task.euclidean <= hi
            assert task.euclidean == pytest.approx(math.dist(task.start, task.goal))
            assert math.isfinite(task.geodesic) and task.geodesic >= task.euclidean - 1e-9
            for xy in (task.start, task.goal):
                cell = wmap.cell(xy)
                assert cell is not None and wmap.clearance[cell] >= ROBOT_RADIUS + 0.1 - 1e-9


def test_doors_stay_open_after_inflation() -> None:
    """Every door gap has free cells for the robot's centre, so furniture never seals one."""
    world = named_world("test-c")
    wmap = WorldMap(world)
    for x0, y0, x1, y1 in world.meta["doors"]:
        assert 0.8 - 1e-9 <= max(x1 - x0, y1 - y0) <= 1.0 + 1e-9
        rows = slice(round(y0 / 0.05), round(y1 / 0.05))
        cols = slice(round(x0 / 0.05), round(x1 / 0.05))
        assert wmap.free[rows, cols].any()


# ----------------------------------------------------------------------------------- geodesics


def _door_path_length(a: tuple[float, float], corner: tuple[float, float], r: float) -> float:
    """Tangent from ``a`` to a circle of radius r round ``corner`` plus the arc up to heading +x
    (the half of a symmetric path over a door jamb)."""
    vx, vy = corner[0] - a[0], corner[1] - a[1]
    d = math.hypot(vx, vy)
    heading = math.atan2(vy, vx) + math.asin(r / d)
    return math.sqrt(d * d - r * r) + r * heading


def test_geodesic_through_a_door_matches_the_exact_length() -> None:
    # 10 x 6 m, a wall at x = 5 from the floor to y = 4, door 4..5, wall again 5..6.
    world = _walled_room(
        10.0,
        6.0,
        (Box(5.0, 2.0, 0.05, 2.0, height=2.5), Box(5.0, 5.5, 0.05, 0.5, height=2.5)),
    )
    a, b = (2.525, 1.525), (7.475, 1.525)
    r = ROBOT_RADIUS
    exact = 2 * _door_path_length(a, (4.95, 4.0), r) + 0.1
    got = geodesic_distance(world, a, b)
    assert got == pytest.approx(exact, rel=0.03)
    assert got > math.dist(a, b) + 2.0  # the straight line is blocked


def test_geodesic_in_open_space_is_close_to_straight() -> None:
    wmap = WorldMap(_walled_room(10.0, 6.0))
    for b in [(8.0, 1.0), (8.0, 2.3), (6.0, 5.0), (1.2, 5.0)]:
        a = (1.0, 1.0)
        got = wmap.geodesic(a, b)
        assert math.dist(a, b) <= got <= 1.03 * math.dist(a, b) + 0.05
        assert wmap.geodesic(b, a) == pytest.approx(got, abs=1e-5)


def test_unreachable_and_blocked_points_are_infinite() -> None:
    world = _walled_room(10.0, 6.0, (Box(5.0, 3.0, 0.05, 3.0, height=2.5),))
    wmap = WorldMap(world)
    assert wmap.n_components == 2
    assert geodesic_distance(wmap, (2.0, 3.0), (8.0, 3.0)) == math.inf
    assert geodesic_distance(wmap, (2.0, 3.0), (5.0, 3.0)) == math.inf  # inside the wall
    assert geodesic_distance(wmap, (2.0, 3.0), (4.9, 3.0)) == math.inf  # touching it
    assert geodesic_distance(wmap, (2.0, 3.0), (50.0, 3.0)) == math.inf  # off the map
    with pytest.raises(ValueError, match="free space"):
        wmap.distance_field((5.0, 3.0))


def test_free_space_keeps_the_robot_disc_off_obstacles() -> None:
    grid = plan_raster(_walled_room(4.0, 3.0, (Box(2.0, 1.5, 0.25, 0.25),)), 0.05)
    free = free_space(grid, ROBOT_RADIUS)
    xs, ys = grid.cell_centers()
    # Distance from each free cell centre to the centre box's edge must be >= the radius.
    dx = np.maximum(np.abs(xs[None, :] - 2.0) - 0.25, 0.0)
    dy = np.maximum(np.abs(ys[:, None] - 1.5) - 0.25, 0.0)
    assert np.all(np.hypot(dx, dy)[free] >= ROBOT_RADIUS - 1e-9)
    assert free[round(1.5 / 0.05), round(1.0 / 0.05)]  # 0.5 m from the box: free


def test_impossible_band_raises_a_clear_error() -> None:
    wmap = WorldMap(named_world("test-b"))
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"band 30-40 m in world 'test-b'"):
        sample_start_goal(wmap, rng, (30.0, 40.0), n=2)
    with pytest.raises(ValueError, match="robot radius"):
        sample_start_goal(wmap, rng, (2.0, 5.0), clearance=0.1)
    with pytest.raises(ValueError, match="band"):
        sample_start_goal(wmap, rng, (5.0, 2.0))


def test_sampler_is_reproducible() -> None:
    wmap = WorldMap(named_world("test-a"))
    runs = [sample_start_goal(wmap, np.random.default_rng(3), (5.0, 8.0), n=4) for _ in range(2)]
    assert runs[0] == runs[1]


# ----------------------------------------------------------------------------------- ROS maps


def _test_map() -> np.ndarray:
    """40 x 30 px: occupied (0) frame, a wall block, an unknown (205) block, rest free (254)."""
    image = np.full((30, 40), 254, dtype=np.uint8)
    image[0, :] = image[-1, :] = image[:, 0] = image[:, -1] = 0
    image[5:10, 10:20] = 0  # image rows 5..9 from the top -> y in [2.0, 2.5] m at 0.1 m
    image[20:25, 25:30] = 205
    return image


@pytest.mark.parametrize("ascii_", [False, True])
def test_ros_map_loader_places_cells_where_expected(tmp_path: Path, ascii_: bool) -> None:
    image = _test_map()
    negate = int(ascii_)  # the ASCII variant also checks negate: stored inverted
    write_pgm(tmp_path / "flat.pgm", 255 - image if negate else image, ascii_=ascii_)
    (tmp_path / "flat.yaml").write_text(
        "image: flat.pgm  # relative to this file\nresolution: 0.1\n"
        f"origin: [-1.0, -2.0, 0.0]\nnegate: {negate}\noccupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
    )
    world = load_world(str(tmp_path / "flat.yaml"))
    assert world.size_m == (4.0, 3.0)
    assert world.meta["ros_origin"] == [-1.0, -2.0, 0.0]
    assert world.meta["resolution"] == 0.1
    blocked = (image != 254)[::-1]  # row 0 at the bottom in the world frame
    assert np.array_equal(rasterize(world, 0.1).occupied, blocked)
    assert len(world.boxes) <= 8  # runs merged into rectangles, not one box per cell
    wall = [b for b in world.boxes if b.kind == "wall" and b.hx == pytest.approx(0.5)]
    assert [(b.cx, b.cy, b.hy) for b in wall] == [pytest.approx((1.5, 2.25, 0.25))]
    unknown = [b for b in world.boxes if b.kind == "unknown"]
    assert [(b.cx, b.cy) for b in unknown] == [pytest.approx((2.75, 0.75))]
    info = describe(world)
    assert info["rooms"] == 0 and info["obstacles"] == 0
    assert info["area_m2"] == pytest.approx((image == 254).sum() * 0.01)
    assert WorldMap(world).n_components == 1


def test_ros_map_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read ROS map"):
        load_ros_map(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("image: x.pgm\n")
    with pytest.raises(ValueError, match="lacks resolution, origin"):
        load_ros_map(tmp_path / "bad.yaml")


def test_merge_cells_covers_the_mask_exactly() -> None:
    mask = np.random.default_rng(0).random((30, 40)) < 0.3
    mask[5:15, 5:30] = True
    cover = np.zeros_like(mask, dtype=int)
    for r0, r1, c0, c1 in merge_cells(mask):
        cover[r0:r1, c0:c1] += 1
    assert np.array_equal(cover, mask.astype(int))


# ----------------------------------------------------------------------------------- drawing, CLI


def test_draw_world_with_overlays(tmp_path: Path) -> None:
    world = named_world("test-b")
    path = np.array([[1.0, 1.0], [3.0, 2.0], [5.0, 4.0]])
    out = draw_world(
        world,
        tmp_path / "b.png",
        trajectories=[path, (path + 0.5, "hl policy", "tab:red")],
        points=[(1.0, 1.0), (5.0, 4.0, "goal"), (3.0, 2.0, "subgoal", "green")],
    )
    assert out == tmp_path / "b.png" and out.read_bytes()[:8] == PNG_MAGIC


def test_cli_show_json_has_describe_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["show", "test-c", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {"name", "seed", "area_m2", "rooms", "size_m", "obstacles"} <= info.keys()
    assert info["name"] == "test-c" and info["rooms"] == 9 and info["obstacles"] > 0


def test_cli_show_summary_and_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "w.png"
    assert main(["show", "--seed", "1000", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("seed-1000 (train, seed 1000)") and "m^2" in out
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_cli_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in TEST_WORLDS)
    assert "val-00" in out and "procgen-test-29" in out
    assert "train: seeds 1000..899999" in out and "900000..999999" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        ([], "required"),
        (["show"], "exactly one of NAME or --seed"),
        (["show", "test-a", "--seed", "3"], "exactly one of NAME or --seed"),
        (["show", "atlantis"], "unknown world 'atlantis'"),
        (["show", "--seed", "x"], "invalid int value"),
        (["show", "--seed", "-4"], "non-negative"),
        (["show", "test-a", "--png", "{tmp}/no/such/dir/w.png"], "cannot write"),
    ],
)
def test_cli_bad_arguments_fail_with_one_line(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) != 0
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pew-nav world: error:"), captured.err
    assert message in lines[0]
    assert captured.out == ""


def test_cli_as_a_module_fails_cleanly() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sim_bridge.worlds.cli", "show", "atlantis"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        "pew-nav world: error: unknown world 'atlantis': expected a named world (test-a, "
        "test-b, test-c, val-NN, procgen-test-NN, val-scan-NN, scan-test-NN), a non-negative "
        "integer seed, or the path of a ROS map .yaml or a Gazebo SDF .world/.sdf"
    ]

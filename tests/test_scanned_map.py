"""Scanned maps: generated homes as a SLAM map shows them, and the val-scan / scan-test suites."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC as SPEC
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.draw import describe, world_split
from sim_bridge.worlds.floorplan import rasterize
from sim_bridge.worlds.generate import generate_world
from sim_bridge.worlds.ros_map import load_ros_map
from sim_bridge.worlds.scanned_map import (
    RESOLUTION,
    ScanStyle,
    save_scanned_map,
    scanned_masks,
    scanned_world,
)
from sim_bridge.worlds.splits import (
    NAMED_WORLDS,
    SCAN_TEST_WORLDS,
    SUITES,
    TEST_SEEDS,
    VAL_SCAN_WORLDS,
    VAL_SEEDS,
    name_split,
)
from training.envs.episodes import build_episode_set

PLAN = generate_world(900_200, target_area=80.0, rooms=5)
STILL = ScanStyle(turn_deg=(0.0, 0.0), edge_noise=0.0, clutter_per_m2=0.0)


def test_scan_suites_sit_in_their_splits_on_seeds_no_other_suite_uses() -> None:
    assert all(w.seed in VAL_SEEDS and w.split == "val" for w in VAL_SCAN_WORLDS.values())
    assert all(w.seed in TEST_SEEDS and w.split == "test" for w in SCAN_TEST_WORLDS.values())
    plan_seeds = {w.seed for w in NAMED_WORLDS.values() if w.style == "plan"}
    scan_seeds = [w.seed for w in NAMED_WORLDS.values() if w.style == "scan"]
    assert plan_seeds.isdisjoint(scan_seeds) and len(set(scan_seeds)) == len(scan_seeds) == 42
    assert name_split("val-scan") == "val" and name_split("scan-test") == "test"
    assert world_split(load_world("val-scan-03")) == "val"
    assert world_split(load_world("scan-test-03")) == "test"
    assert SUITES["val-scan"][0] == "val-scan-00" and len(SUITES["scan-test"]) == 30


def test_a_scanned_world_is_a_function_of_its_name() -> None:
    a, b = load_world("val-scan-04"), load_world("val-scan-04")
    assert a.to_json() == b.to_json()
    assert a.meta["source"] == "scanned" and a.seed == VAL_SCAN_WORLDS["val-scan-04"].seed
    assert load_world("val-scan-05").boxes != a.boxes


def test_without_turn_noise_or_clutter_the_scan_is_the_plan_rasterised() -> None:
    occupied, unknown = scanned_masks(PLAN, 1, STILL)
    plan = rasterize(PLAN, RESOLUTION).occupied
    border = round(0.5 / RESOLUTION)
    inner = occupied[border : border + plan.shape[0], border : border + plan.shape[1]]
    # Cell centres of an unturned plan can sit on a box face; allow that rounding only.
    assert np.mean(inner != plan) < 0.002
    assert unknown[:border].all() and unknown[:, :border].all()
    assert not unknown[border + 2 : border + plan.shape[0] - 2, border + 2].any()


def test_the_default_style_turns_roughens_and_clutters_the_plan() -> None:
    world = scanned_world(PLAN, 3)
    style = ScanStyle()
    occupied, _ = scanned_masks(PLAN, 3, style)
    still, _ = scanned_masks(PLAN, 3, ScanStyle(edge_noise=0.0, clutter_per_m2=0.0))
    changed = np.mean(occupied != still)
    # Ragged edges change a share of cells well above zero and well below the whole map.
    assert 0.003 < changed < 0.05
    # Turned: the plan's long straight walls are gone, only staircase runs remain.
    walls = [b for b in world.boxes if b.kind == "wall"]
    longest_plan = max(2 * max(b.hx, b.hy) for b in PLAN.boxes if b.kind == "wall")
    assert max(2 * max(b.hx, b.hy) for b in walls) < 0.5 * longest_plan
    free_plan = describe(PLAN)["area_m2"]
    assert abs(describe(world)["area_m2"] - free_plan) / free_plan < 0.1


def test_the_saved_ros_map_loads_back_into_the_same_world(tmp_path: Path) -> None:
    path = save_scanned_map(PLAN, 2, tmp_path / "home.yaml")
    loaded = load_ros_map(path)
    made = scanned_world(PLAN, 2, name="home")
    assert loaded.boxes == made.boxes and loaded.size_m == made.size_m
    assert loaded.meta["known_box"] == made.meta["known_box"]


def test_every_bin_fills_on_the_scan_suites_episodes() -> None:
    eps = build_episode_set(("val-scan",), ((2.0, 5.0), (8.0, 10.0)), 12, 0, SPEC)
    for band in range(2):
        cell = eps.cells[(0, band)]
        assert len(cell) == 12
        assert all(math.isfinite(e.geodesic) and e.geodesic >= 2.0 for e in cell)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"turn_deg": (30.0, 10.0)}, "turn_deg"),
        ({"edge_noise": 0.7}, "edge_noise"),
        ({"clutter_per_m2": -1.0}, "clutter"),
    ],
)
def test_a_bad_style_is_refused_by_name(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ScanStyle(**kwargs)


def test_the_ablation_variants_bracket_the_suite(capsys: pytest.CaptureFixture) -> None:
    from benchmarks.scan_ablation import VARIANTS, loader, main

    full = loader(VARIANTS["scanned (val-scan)"], load_world)
    assert full("val-scan-02").to_json() == load_world("val-scan-02").to_json()
    plan = loader(VARIANTS["plan"], load_world)("val-scan-02")
    assert plan.meta.get("source") != "scanned" and plan.rooms
    assert loader(None, load_world)("val-03").to_json() == load_world("val-03").to_json()
    main(["--ll-episodes", "32", "--methods", "", "--variants", "plan,clutter only"])
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    assert [r[0] for r in rows] == ["plan", "clutter"] and all(r[-1] == "32" for r in rows)
    with pytest.raises(SystemExit):
        main(["--variants", "sideways"])

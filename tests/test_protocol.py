"""The evaluation protocol: splits, episodes keyed by world identity, records, paired tests, DWA."""

from __future__ import annotations

import json
import math
import shutil
import types
from pathlib import Path

import numpy as np
import pytest

from pew_runtime.contract.dwa import DWAConfig, DWAController
from pew_runtime.contract.spec import DEFAULT_SPEC as SPEC
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.draw import describe, world_split
from sim_bridge.worlds.splits import (
    NAMED_WORLDS,
    PROCGEN_TEST_WORLDS,
    TEST_SEEDS,
    TRAIN_SEEDS,
    VAL_SEEDS,
    VAL_WORLDS,
    expand_entries,
)
from training.envs.episodes import (
    behaviour_counts,
    build_episode_set,
    episode_record,
    world_identity,
)
from training.evaluation.stats import comparisons, mcnemar_exact

BINS = ((2.0, 5.0), (5.0, 8.0))


def _cell(eps, entry: str, band: int = 0) -> list:
    return eps.cells[(eps.entries.index(entry), band)]


def test_splits_are_disjoint_and_named_worlds_fall_in_theirs() -> None:
    assert set(TRAIN_SEEDS).isdisjoint(VAL_SEEDS)
    assert max(TRAIN_SEEDS) < min(VAL_SEEDS) and max(VAL_SEEDS) < min(TEST_SEEDS)
    assert all(w.seed in VAL_SEEDS and w.split == "val" for w in VAL_WORLDS.values())
    assert all(w.seed in TEST_SEEDS for w in PROCGEN_TEST_WORLDS.values())
    assert len(PROCGEN_TEST_WORLDS) >= 30
    assert {"test-a", "test-b", "test-c"}.isdisjoint(VAL_WORLDS)
    assert world_split(load_world("val-03")) == "val"
    assert world_split(load_world("procgen-test-07")) == "test"
    assert world_split(load_world("test-a")) == "test"
    assert world_split(load_world(TRAIN_SEEDS.start + 5)) == "train"
    assert expand_entries(["test"]) == ("test-a", "test-b", "test-c", "procgen-test")


def test_procgen_test_homes_are_sized_like_real_ones() -> None:
    infos = [describe(load_world(n)) for n in list(PROCGEN_TEST_WORLDS)[::6]]
    areas = [i["area_m2"] for i in infos]
    rooms = {n.rooms for n in PROCGEN_TEST_WORLDS.values()}
    assert min(areas) < 70 and max(areas) > 140 and all(55 <= a <= 170 for a in areas)
    assert rooms == set(range(3, 10))


def test_episodes_depend_on_world_identity_not_on_what_else_is_listed() -> None:
    alone = build_episode_set(("test-b",), BINS[1:], 6, 0, SPEC)
    crowd = build_episode_set(("1234", "test-a", "test-b"), BINS, 6, 0, SPEC)
    a = [(e.start, e.goal) for e in alone.cells[(0, 0)]]
    b = [(e.start, e.goal) for e in crowd.cells[(2, 1)]]
    assert a == b
    # a prefix of a longer run, and another seed gives other episodes
    longer = build_episode_set(("test-b",), BINS[1:], 9, 0, SPEC)
    assert [(e.start, e.goal) for e in longer.cells[(0, 0)]][:6] == a
    other = build_episode_set(("test-b",), BINS[1:], 6, 1, SPEC)
    assert [(e.start, e.goal) for e in other.cells[(0, 0)]] != a


def test_a_suite_pools_its_worlds_with_each_worlds_own_episodes() -> None:
    suite = build_episode_set(("val",), BINS[:1], 2 * len(VAL_WORLDS), 0, SPEC)
    cell = _cell(suite, "val")
    assert [suite.names[e.world] for e in cell[: len(VAL_WORLDS)]] == list(VAL_WORLDS)
    single = build_episode_set(("val-05",), BINS[:1], 2, 0, SPEC)
    from_suite = [e for e in cell if suite.names[e.world] == "val-05"]
    assert [(e.start, e.goal) for e in from_suite] == [
        (e.start, e.goal) for e in single.cells[(0, 0)]
    ]


def test_map_worlds_are_keyed_by_content(tmp_path: Path) -> None:
    grid = np.full((60, 80), 254, np.uint8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 0
    header = b"P5\n80 60\n255\n"
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "m.pgm").write_bytes(header + grid.tobytes())
        (tmp_path / name / "m.yaml").write_text(
            "image: m.pgm\nresolution: 0.1\norigin: [-1.0, 2.0, 0.0]\n"
            "occupied_thresh: 0.65\nfree_thresh: 0.196\nnegate: 0\n"
        )
    ids = [world_identity(load_world(tmp_path / n / "m.yaml")) for n in ("a", "b")]
    assert ids[0] == ids[1] and ids[0].startswith("map:")
    eps = [build_episode_set((str(tmp_path / n / "m.yaml"),), BINS[:1], 3, 0, SPEC) for n in "ab"]
    assert [e.start for e in eps[0].cells[(0, 0)]] == [e.start for e in eps[1].cells[(0, 0)]]
    # records of a map world are in the map's own frame: the world frame plus the origin
    e = eps[0].cells[(0, 0)][0]
    raw = {"outcome": "timeout", "path_length_m": 1.0, "time_s": 2.0}
    rec = episode_record(eps[0], e, raw)
    assert rec["start"][:2] == pytest.approx([e.start[0] - 1.0, e.start[1] + 2.0])
    assert rec["goal"] == pytest.approx([e.goal[0] - 1.0, e.goal[1] + 2.0])


def test_mcnemar_exact_matches_the_binomial_by_hand() -> None:
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(5, 5) == 1.0
    # 0 vs 6: 2 * 0.5**6
    assert math.isclose(mcnemar_exact(0, 6), 2 * 0.5**6)
    # 1 vs 9: 2 * (1 + 10) / 2**10
    assert math.isclose(mcnemar_exact(9, 1), 2 * 11 / 1024)
    assert mcnemar_exact(2000, 2100) < 0.2 and mcnemar_exact(1000, 1200) < 1e-4


def _row(method: str, world: str, outcomes: str) -> dict:
    eps = [
        {
            "world": world,
            "index": k,
            "start": [float(k), 0.0, 0.0],
            "goal": [0.0, 1.0],
            "outcome": "arrived" if c == "1" else "timeout",
        }
        for k, c in enumerate(outcomes)
    ]
    return {"method": method, "world": world, "bin": "2-5", "episodes": eps}


def test_comparisons_pair_episodes_per_world_and_pooled() -> None:
    rows = [
        _row("a", "w1", "1111110000"),
        _row("b", "w1", "1000000000"),
        _row("a", "w2", "1100000000"),
        _row("b", "w2", "1100000011"),
    ]
    by = {(c["world"]): c for c in comparisons(rows)}
    assert (by["w1"]["a_only"], by["w1"]["b_only"], by["w1"]["n"]) == (5, 0, 10)
    assert (by["w2"]["a_only"], by["w2"]["b_only"]) == (0, 2)
    assert (by["all"]["a_only"], by["all"]["b_only"], by["all"]["n"]) == (5, 2, 20)
    assert math.isclose(by["w1"]["p_value"], 2 * 0.5**5)


def test_behaviour_counts_find_reversals_and_abandoned_subgoals() -> None:
    n_grid = SPEC.subgoals.n_grid
    plus, minus = n_grid, n_grid + 1  # +pi/7 and -pi/7
    actions = [0, plus, minus, plus, 3, minus, minus]
    ends = ["reached", "rotated", "rotated", "rotated", "timed_out", "rotated", "rotated"]
    got = behaviour_counts(actions, ends, SPEC)
    assert got == {
        "decisions": 7,
        "rotation_decisions": 5,
        "turn_reversals": 2,
        "abandoned_subgoals": 1,
    }


def _obs(beams: np.ndarray, dist: float, bearing: float, wheels=(0.0, 0.0)) -> np.ndarray:
    return np.concatenate([beams, [dist, bearing], wheels]).astype(np.float32)


def test_dwa_drives_at_an_open_goal_and_never_into_a_wall() -> None:
    ctrl = DWAController(SPEC)
    nb = SPEC.lidar.policy_beams
    top = SPEC.robot.max_wheel_speed
    open_room = np.ones(nb, np.float32)
    left, right = ctrl.wheels(_obs(open_room, 4.0, 0.0, (top, top)))
    assert left > 0.8 * top and right > 0.8 * top  # straight on, near full speed
    left, right = ctrl.wheels(_obs(open_room, 4.0, 1.5))
    assert right > left  # goal to the left: turn left
    # a wall 0.25 m ahead across the front sectors, moving at full speed: must slow down
    wall = open_room.copy()
    front = np.abs(SPEC.lidar.angle_min + (np.arange(nb) + 0.5) * 2 * np.pi / nb) < 1.0
    wall[front] = 0.25 / SPEC.lidar.range_max
    left, right = ctrl.wheels(_obs(wall, 4.0, 0.0, (top, top)))
    assert (left + right) / 2 < 0.6 * top
    assert np.all(np.isfinite(ctrl.wheels(_obs(wall, float("nan"), 0.0))))


def test_dwa_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match=r"dwa\.horizon_s"):
        DWAConfig(horizon_s=-1)
    with pytest.raises(ValueError, match="unknown dwa key"):
        DWAConfig.from_dict({"horizon": 1.0})
    with pytest.raises(ValueError, match=r"dwa\.wheel_samples"):
        DWAConfig(wheel_samples=1000)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Tiny trained checkpoints of ddpg-flat (ci preset), recording their training worlds."""
    from training.cli import main as train_main

    root = tmp_path_factory.mktemp("protocol-models")
    for seed in (0, 1):
        run = root / f"run{seed}"
        assert (
            train_main(["ddpg-flat", "--preset", "ci", "--out", str(run), "--seed", str(seed)]) == 0
        )
        (root / f"seed{seed}").mkdir()
        shutil.copy(run / "checkpoint.pt", root / f"seed{seed}" / "ddpg_flat.pt")
    return root


def test_eval_writes_per_episode_records_comparisons_and_seed_spread(
    models: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from training.eval_cli import main as eval_main

    out = tmp_path / "r.json"
    argv = [
        "--methods", "ddpg-flat,dwa", "--worlds", "test-b,seed-1100", "--bins", "2-5",
        "--episodes", "4", "--models-seeds", f"ddpg-flat={models / 'seed0'},{models / 'seed1'}",
        "--json", str(out), "--md", str(tmp_path / "r.md"),
        "--trajectories", str(tmp_path / "traj"),
    ]  # fmt: skip
    assert eval_main(argv) == 0
    err = capsys.readouterr().err
    # the ci preset trains on the first policy world, seed-1100, which is evaluated here
    assert "was trained on evaluated world(s) seed-1100" in err
    report = json.loads(out.read_text())
    rows = report["results"]
    assert {(r["method"], r.get("model_seed")) for r in rows} == {
        ("ddpg-flat", 0),
        ("ddpg-flat", 1),
        ("dwa", None),
    }
    for r in rows:
        assert len(r["episodes"]) == 4 and 0.0 <= r["sct"] <= r["spl"] + 1e-9 <= 1.0 + 1e-9
        for e in r["episodes"]:
            assert set(e) >= {"start", "goal", "geodesic_m", "outcome", "path_length_m", "time_s"}
            assert e["outcome"] in ("arrived", "collision", "timeout") and len(e["start"]) == 3
            # in-process runs record where the robot ended; an arrival ends at the goal
            assert e["end_distance_m"] >= 0
            if e["outcome"] == "arrived":
                assert e["end_distance_m"] <= SPEC.control.goal_radius + 1e-9
    # both seeds and dwa ran the same episodes
    starts = {
        tuple(tuple(e["start"]) for e in r["episodes"]) for r in rows if r["world"] == "test-b"
    }
    assert len(starts) == 1
    pooled = [c for c in report["comparisons"] if c["world"] == "all"]
    assert len(pooled) == 1 and pooled[0]["n"] == 8
    assert {s["method"] for s in report["seed_spread"]} == {"ddpg-flat"}
    assert "Paired comparisons" in (tmp_path / "r.md").read_text()
    assert sorted(p.name for p in (tmp_path / "traj").iterdir())[0].startswith("seed-1100_2-5m")


def test_eval_refuses_bad_seed_lists(models: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.eval_cli import main as eval_main

    base = ["--methods", "ddpg-flat", "--worlds", "test-b", "--episodes", "1"]
    assert eval_main([*base, "--models-seeds", "ddpg-flat"]) == 2
    assert "METHOD=DIR0" in capsys.readouterr().err
    assert eval_main([*base, "--models-seeds", "hl-lidar=/nope"]) == 2
    assert "not among --methods" in capsys.readouterr().err
    assert eval_main([*base, "--models-seeds", "ddpg-flat=/nope/x"]) == 2
    assert "no directory /nope/x" in capsys.readouterr().err


def test_all_named_worlds_load() -> None:
    # one generation per named world; a failing seed/area/rooms combination shows up here
    assert all(load_world(n).name == n for n in NAMED_WORLDS)


def test_runtime_with_the_dwa_controller_drives_to_the_goal_without_models() -> None:
    import dataclasses

    from pew_runtime.contract.dwa import DWAModel
    from pew_runtime.node.config import NavigationConfig, RuntimeConfig
    from pew_runtime.node.inputs import Inputs
    from pew_runtime.node.loops import FakeClock
    from pew_runtime.node.navigator import NavState
    from pew_runtime.node.runtime import Runtime
    from pew_runtime.wire.types import Clock, GoalPose, Odometry, Scan

    cfg = RuntimeConfig(navigation=NavigationConfig(controller="dwa"))
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, enabled=True))
    sent: list[tuple[str, object]] = []
    out = types.SimpleNamespace(put=lambda topic, msg: sent.append((topic, msg)), close=list)
    with pytest.raises(ValueError, match="missing"):
        Runtime({}, Inputs.create(SPEC, cfg, FakeClock()), out, SPEC, cfg)
    clock = FakeClock()
    rt = Runtime(
        {"ll": DWAModel(SPEC)}, Inputs.create(SPEC, cfg, clock), out, SPEC, cfg, clock=clock
    )
    rt.inputs.goal.offer(GoalPose(0.0, 3.0, 0.0))
    x, v = 0.0, 0.0
    for step in range(90):  # an open room: drive along x towards the goal 3 m ahead
        t = round(0.1 * step, 6)
        rt.inputs.clock.offer(Clock(t))
        rt.inputs.odom.offer(Odometry(t, x, 0.0, 0.0, vx=v))
        rt.inputs.scan.offer(Scan.for_spec(t, np.full(SPEC.lidar.beams, 5.0, np.float32), SPEC))
        assert rt.sim_step(wait_s=0.0)
        wheels = [m for topic, m in sent if topic == "cmd_wheels"][-1]
        v = SPEC.robot.wheel_radius * (wheels.left + wheels.right) / 2
        x += 0.1 * v
        if rt.state() == NavState.ARRIVED:
            break
    snap = rt.snapshot()
    assert rt.state() == NavState.ARRIVED and snap["counts"]["errors"] == 0
    assert rt.nav.counts["decisions"] == 1  # the goal itself, once: never abandoned
    assert rt.nav.counts["abandoned"] == rt.nav.counts["timed_out"] == 0
    subgoals = [m for topic, m in sent if topic == "subgoal"]
    assert len(subgoals) == 1 and (subgoals[0].x, subgoals[0].y) == (3.0, 0.0)


def test_one_row_builder_for_every_way_of_running_a_cell() -> None:
    from training.evaluation.evaluate import EvalConfig, cell_row, result_row

    cfg = EvalConfig(methods=("ddpg-flat",), worlds=("test-a",), bins=BINS[:1], episodes=2)
    eps = build_episode_set(cfg.worlds, cfg.bins, cfg.episodes, cfg.seed, SPEC)
    cell = eps.cells[(0, 0)]
    raw = [
        {"outcome": "arrived", "path_length_m": 4.0, "time_s": 9.0, "decisions": 3},
        {"outcome": "collision", "path_length_m": 1.0, "time_s": 2.0, "decisions": 1},
    ]
    row = cell_row(cfg, eps, "ddpg-flat", (0, 0), raw, SPEC)
    assert [r["world_name"] for r in raw] == ["test-a", "test-a"]  # what trajectories load
    records = [episode_record(eps, e, r) for e, r in zip(cell, raw, strict=True)]
    by_hand = result_row("ddpg-flat", "test-a", BINS[0], records, SPEC)
    assert row == by_hand and list(row) == list(by_hand)
    assert row["bin"] == "2-5" and row["n"] == 2 and row["success_rate"] == 0.5
    seeded = cell_row(cfg, eps, "ddpg-flat", (0, 0), raw, SPEC, seed_index=1, models=Path("m1"))
    assert list(seeded)[:5] == ["method", "world", "bin", "model_seed", "models"]
    assert (seeded["model_seed"], seeded["models"]) == (1, "m1")


def test_drawn_episodes_picks_the_first_or_the_failed_ones_of_a_cell() -> None:
    from training.evaluation.report import drawn_episodes

    outcomes = {
        "a": ["arrived", "timeout", "arrived", "arrived", "collision"],
        "b": ["arrived", "arrived", "arrived", "collision", "arrived"],
    }
    raw = {(m, 0, 0): [{"outcome": o} for o in seq] for m, seq in outcomes.items()}
    assert drawn_episodes(raw, ["a", "b"], (0, 0), "first", 2) == [0, 1]
    # an episode is drawn when any method failed it, so both paths show on one picture
    assert drawn_episodes(raw, ["a", "b"], (0, 0), "failures", 5) == [1, 3, 4]
    assert drawn_episodes(raw, ["b"], (0, 0), "failures", 1) == [3]
    assert drawn_episodes(raw, ["a"], (1, 0), "failures", 2) == []  # no such cell
    with pytest.raises(ValueError, match="pick must be one of"):
        drawn_episodes(raw, ["a"], (0, 0), "worst", 2)

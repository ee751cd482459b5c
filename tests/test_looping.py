"""The looping measures in episode records: revisits, backward subgoals, time since the best
distance, and why a timeout ran out of time."""

from __future__ import annotations

import numpy as np
import pytest

from pew_runtime.contract.navigation import (
    MAX_VISIT_CELLS,
    VISIT_CELL_M,
    VisitMemory,
    grid_points,
    visit_penalised,
)
from pew_runtime.contract.spec import DEFAULT_SPEC
from training.envs.episodes import looping_measures, timeout_cause
from training.evaluation.evaluate import summarise
from training.evaluation.report import looping_table

GOAL = (10.0, 0.0)


def straight(n: int = 101) -> np.ndarray:
    return np.stack([np.linspace(0.0, 9.0, n), np.zeros(n)], axis=1)


def circling(laps: int = 4, n: int = 400) -> np.ndarray:
    """Laps around a 1 m circle centred 5 m from the goal, after driving there."""
    t = np.linspace(0.0, 2 * np.pi * laps, n)
    loop = np.stack([5.0 + np.cos(t), np.sin(t)], axis=1)
    return np.concatenate([straight(60)[:, :] * [6 / 9, 0], loop])


def test_a_straight_drive_revisits_nothing_and_ends_at_its_best() -> None:
    m = looping_measures(straight(), [(3.0, 0.0), (6.0, 0.0), (9.0, 0.0)], GOAL, 10.0)
    assert m["cell_revisits"] == 0 and m["backward_subgoals"] == 0
    assert m["best_distance_m"] == pytest.approx(1.0)
    assert m["time_since_best_s"] == pytest.approx(0.0)


def test_circling_counts_each_return_to_a_cell_and_the_time_since_the_best() -> None:
    xy = circling(laps=4)
    subgoals = [(6.0, 0.0), (4.0, 0.0), (6.0, 0.0), (4.0, 0.0)]
    m = looping_measures(xy, subgoals, GOAL, 46.0)
    # Every lap after the first enters the circle's cells again (a 1 m circle crosses ~8).
    assert m["cell_revisits"] >= 3 * 6
    assert m["backward_subgoals"] == 2  # 6 -> 4 m along x: 2 m farther from the goal, twice
    # The best distance (4 m) came on arrival at the circle; the laps never came closer, so
    # the time since the best is the laps' time: 400 of the 459 positions.
    assert m["best_distance_m"] == pytest.approx(4.0, abs=0.02)
    assert m["time_since_best_s"] == pytest.approx(46.0 * 399 / 458, rel=0.01)


def test_timeouts_are_told_apart_by_cause() -> None:
    base = {"outcome": "timeout", "end_distance_m": 5.0, "time_since_best_s": 60.0}
    assert timeout_cause({**base, "end_distance_m": 0.6, "cell_revisits": 0}) == "near-goal"
    assert timeout_cause({**base, "time_since_best_s": 3.0, "cell_revisits": 9}) == (
        "still-progressing"
    )
    assert timeout_cause({**base, "cell_revisits": 12}) == "looping"
    assert timeout_cause({**base, "cell_revisits": 1}) == "stuck"
    assert timeout_cause({**base, "outcome": "arrived", "cell_revisits": 12}) is None
    assert timeout_cause({"outcome": "timeout"}) is None  # no trajectory, no measures


def test_a_cell_summarises_and_tabulates_the_looping() -> None:
    records = [
        {"outcome": "arrived", "geodesic_m": 5.0, "path_length_m": 6.0, "time_s": 20.0,
         "cell_revisits": 0, "backward_subgoals": 0, "time_since_best_s": 0.0},
        {"outcome": "timeout", "geodesic_m": 5.0, "path_length_m": 30.0, "time_s": 120.0,
         "cell_revisits": 20, "backward_subgoals": 4, "time_since_best_s": 80.0,
         "timeout_cause": "looping"},
    ]  # fmt: skip
    row = summarise(records)
    assert row["mean_cell_revisits"] == 10.0 and row["timeout_causes"] == {"looping": 1}
    report = {"results": [{"method": "pew-hrl", "world": "val", "bin": "8-10", **row}]}
    table = looping_table(report)
    assert "| pew-hrl | - | val | 8-10 | 1 | 10.0 | 2.0 | 40.0 | 0 | 0 | 1 | 0 |" in table


def test_the_visit_memory_counts_entries_not_ticks_and_stays_bounded() -> None:
    memory = VisitMemory()
    for x in np.linspace(0.1, 0.4, 10):  # ten ticks inside one cell: one entry
        memory.add(float(x), 0.1)
    memory.add(0.7, 0.1)  # the next cell
    memory.add(0.2, 0.1)  # back: the first cell entered a second time
    assert memory.entries(np.array([[0.3, 0.3], [0.6, 0.4], [5.0, 5.0]])).tolist() == [2, 1, 0]
    for i in range(MAX_VISIT_CELLS + 10):  # a long drive forgets its oldest cells
        memory.add(i * VISIT_CELL_M + 0.1, 50.0)
    assert memory.entries(np.array([[0.3, 0.3]]))[0] == 0
    memory.reset()
    assert memory.entries(np.array([[0.7, 0.1]]))[0] == 0


def test_visited_subgoals_lose_value_and_rotations_keep_theirs() -> None:
    n_grid = DEFAULT_SPEC.subgoals.n_grid
    q = np.linspace(0.0, 1.0, DEFAULT_SPEC.subgoals.n_actions)
    q[0] = 2.0  # the best action: a grid subgoal...
    entries = np.zeros(n_grid)
    entries[0] = 3  # ...in a place entered three times
    scored = visit_penalised(q, entries, 1.0, DEFAULT_SPEC)
    spread = q.max() - q.min()
    assert scored[0] == pytest.approx(2.0 - spread * (1 - 2**-3))
    np.testing.assert_array_equal(scored[1:], q[1:])  # unvisited and rotations unchanged
    assert scored.argmax() != 0
    np.testing.assert_array_equal(visit_penalised(q, entries, 0.0, DEFAULT_SPEC), q)
    points = grid_points(np.array([1.0, 2.0, 0.0]), DEFAULT_SPEC)
    assert points.shape == (n_grid, 2) and np.all(points[:, 0] > 1.0)  # all in front of it

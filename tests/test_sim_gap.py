"""The bridge's pybullet robot matches the training env's within measured tolerances
(benchmarks/sim_gap.py; docs/training.md, "The robot's dynamics")."""

from __future__ import annotations

import pytest

pytest.importorskip("pybullet")

from benchmarks.sim_gap import main, measure


def test_pybullet_and_the_grid_env_agree_on_motion_and_lidar() -> None:
    r = measure("val-00", 20, seed=0)
    for step in ("straight", "turn"):  # a full-speed step is followed within one LL period
        assert r["dynamics"][step]["t63_s"] <= 0.1, r["dynamics"][step]
        assert r["dynamics"][step]["model"]["t63_s"] <= 0.1
    assert r["stop_distance_m"] < 0.03
    assert r["drift_3s"]["position_m"]["p50"] < 0.05  # (0.087 m with the old casters)
    assert r["drift_3s"]["yaw_rad"]["p50"] < 0.25  # (0.53 rad with the old casters)
    assert r["lidar"]["abs_diff_m"]["p50"] < 0.005 and r["lidar"]["beams_over_5cm"] < 0.01
    # pybullet's contact test (5 mm tolerance) never fires 1 cm or more from the grid's cells
    for band, (hits, _) in r["contact"]["pybullet_contacts_by_grid_clearance"].items():
        if not band.startswith("0-"):
            assert hits == 0, band


def test_a_bad_world_is_a_one_line_error(capsys) -> None:
    assert main(["--world", "no-such-world", "--poses", "10"]) == 2
    assert "unknown world" in capsys.readouterr().err

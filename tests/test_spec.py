import dataclasses
import math

import pytest

from pew_runtime.contract.spec import (
    DEFAULT_SPEC,
    LidarSpec,
    RobotSpec,
    Spec,
    SpecError,
    SubgoalSpec,
)


def test_defaults_match_design():
    s = DEFAULT_SPEC
    assert s.robot.body_radius == 0.18
    assert math.isclose(s.robot.max_linear_speed, 0.5, abs_tol=0.01)
    assert s.lidar.beams == 360 and s.lidar.range_max == 5.6
    assert s.subgoals.n_grid == 9 and s.subgoals.n_rotations == 14 and s.subgoals.n_actions == 23
    assert s.control.ll_period_s == pytest.approx(0.1)
    assert s.pew_dim == 45
    assert s.ll_obs_dim == 40 + 4 and s.hl_obs_dim == 40 + 2 + 45


def test_json_round_trip_default_and_modified():
    assert Spec.from_json(DEFAULT_SPEC.to_json()) == DEFAULT_SPEC
    custom = dataclasses.replace(
        DEFAULT_SPEC,
        lidar=LidarSpec(beams=720, policy_beams=60, range_max=8.0),
        subgoals=SubgoalSpec(grid_x=(0.4, 0.8), grid_y=(0.3, -0.3), rotation_steps=4),
    )
    back = Spec.from_json(custom.to_json())
    assert back == custom
    assert back.subgoals.grid_x == (0.4, 0.8)  # lists from JSON come back as tuples
    assert back.to_json() == custom.to_json()


def test_grid_and_rotation_order():
    sub = DEFAULT_SPEC.subgoals
    assert sub.grid_points()[:3] == [(0.5, 0.5), (0.5, 0.0), (0.5, -0.5)]
    angles = sub.rotation_angles()
    assert len(angles) == 14
    assert angles[0] == pytest.approx(math.pi / 7) and angles[1] == pytest.approx(-math.pi / 7)
    assert max(abs(a) for a in angles) == pytest.approx(math.pi)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: LidarSpec(range_min=-0.1), "range_min"),
        (lambda: LidarSpec(beams=360, policy_beams=7), "divide"),
        (lambda: LidarSpec(range_min=3.0, range_max=2.0), "range_max"),
        (lambda: RobotSpec(body_radius=0.0), "body_radius"),
        (lambda: SubgoalSpec(grid_x=(-0.5,)), "grid_x"),
    ],
)
def test_validation_names_the_field(make, message):
    with pytest.raises(SpecError, match=message):
        make()


def test_from_dict_rejects_unknown_and_malformed():
    with pytest.raises(SpecError, match="unknown spec section"):
        Spec.from_dict({"lidarr": {}})
    with pytest.raises(SpecError, match="unknown field"):
        Spec.from_dict({"lidar": {"beam": 10}})
    with pytest.raises(SpecError, match="not valid JSON"):
        Spec.from_json("{nope")
    with pytest.raises(SpecError, match="version"):
        Spec.from_dict({"version": 99})


def test_differences_name_the_field():
    other = dataclasses.replace(DEFAULT_SPEC, lidar=LidarSpec(range_max=8.0))
    diffs = DEFAULT_SPEC.differences(other)
    assert diffs == ["lidar.range_max: 5.6 != 8.0"]
    assert DEFAULT_SPEC.differences(Spec()) == []

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pew_runtime.contract.controllers import body_to_wheels
from pew_runtime.contract.observation import (
    LLObservationBuffer,
    ObservationError,
    clean_ranges,
    grid_subgoals,
    hl_observation,
    ll_observation,
    occupancy_view,
    polar,
    polar_point,
    policy_beams,
    to_robot_frame,
    to_world_frame,
)
from pew_runtime.contract.spec import DEFAULT_SPEC

LIDAR, OCC = DEFAULT_SPEC.lidar, DEFAULT_SPEC.occupancy
ANGLES = LIDAR.angle_min + np.arange(LIDAR.beams) * LIDAR.angle_increment
CENTRES = (np.arange(OCC.cells) + 0.5 - OCC.cells / 2) * OCC.resolution


def corridor_scan(half_width: float) -> np.ndarray:
    """Ranges inside an infinitely long corridor along the robot's x axis."""
    s = np.abs(np.sin(ANGLES))
    with np.errstate(divide="ignore"):
        r = np.where(s > 1e-9, half_width / s, np.inf)
    return np.where(r > LIDAR.range_max, np.inf, r).astype(np.float32)


def test_policy_beams_min_pool_and_nan_inf():
    scan = np.full(360, 3.0, np.float32)
    scan[0] = 1.0  # one close return in the first sector
    scan[100:110] = np.nan
    scan[200] = np.inf
    scan[300] = -np.inf
    scan[50] = 0.0  # below range_min
    beams = policy_beams(scan, LIDAR)
    assert beams.shape == (40,) and beams.dtype == np.float32
    assert beams[0] == pytest.approx(1.0 / 5.6)
    assert beams[5] == pytest.approx(0.05 / 5.6)  # clipped to range_min, not treated as free
    assert beams[11] == pytest.approx(3.0 / 5.6)  # NaN sector: min of 3.0 and max range
    assert np.all((beams >= 0) & (beams <= 1))
    # An all-NaN scan is "nothing in range".
    np.testing.assert_allclose(policy_beams(np.full(360, np.nan), LIDAR), 1.0)


def test_policy_beams_batch_and_wrong_length():
    batch = np.random.default_rng(0).uniform(0.1, 5, (4, 7, 360))
    assert policy_beams(batch, LIDAR).shape == (4, 7, 40)
    with pytest.raises(ObservationError, match="beams"):
        policy_beams(np.ones(359), LIDAR)


def test_occupancy_view_all_inf_is_all_free():
    view = occupancy_view(np.full(360, np.inf), LIDAR, OCC)
    assert view.shape == (128, 128) and view.dtype == np.uint8
    # range_max (5.6 m) exceeds the view's corner distance (4.5 m).
    assert view.all()


def test_occupancy_view_closed_room():
    # A 2 m circle around the robot: free inside, occupied outside.
    view = occupancy_view(np.full(360, 2.0), LIDAR, OCC)
    x, y = np.meshgrid(CENTRES, CENTRES, indexing="ij")
    r = np.hypot(x, y)
    assert view[r < 1.95].all()
    assert not view[r > 2.05].any()
    expected = math.pi * 2.0**2 / OCC.extent_m**2
    assert view.mean() == pytest.approx(expected, rel=0.03)


def test_occupancy_view_corridor_orientation():
    # A corridor along x, 1 m wide: free cells form a horizontal band |y| < 0.5 along i.
    view = occupancy_view(corridor_scan(0.5), LIDAR, OCC)
    y = CENTRES[None, :].repeat(OCC.cells, 0)
    assert not view[np.abs(y) > 0.56].any()
    # Away from the far ends the band is free (beams are 1 degree apart so the band's
    # edges at distance get sparse; check its middle).
    x = CENTRES[:, None].repeat(OCC.cells, 1)
    core = (np.abs(y) < 0.4) & (np.abs(x) < 2.5)
    assert view[core].mean() > 0.99


def test_polar_and_frames():
    pose = np.array([1.0, 2.0, math.pi / 2])
    d, bearing = polar(pose, np.array([1.0, 4.0]))
    assert d == pytest.approx(2.0) and bearing == pytest.approx(0.0, abs=1e-6)
    d, bearing = polar(pose, np.array([0.0, 2.0]))  # to the robot's left
    assert bearing == pytest.approx(math.pi / 2)
    pts = np.array([[0.5, 0.5], [1.5, -0.5]])
    back = to_robot_frame(pose, to_world_frame(pose, pts))
    np.testing.assert_allclose(back, pts, atol=1e-12)


def test_grid_subgoals_in_front():
    g = grid_subgoals(DEFAULT_SPEC)
    assert g.shape == (9, 2) and (g[:, 0] > 0).all()
    world = to_world_frame(np.array([0.0, 0.0, math.pi]), g)  # facing -x
    assert (world[:, 0] < 0).all()


def test_observation_vectors():
    scan = np.full(360, 2.0, np.float32)
    ll = ll_observation(scan, np.array([1.0, 0.2]), np.array([3.0, -3.0]), DEFAULT_SPEC)
    assert ll.shape == (DEFAULT_SPEC.ll_obs_dim,) and ll.dtype == np.float32
    np.testing.assert_allclose(ll[-4:], [1.0, 0.2, 3.0, -3.0], rtol=1e-6)
    hl = hl_observation(scan, np.array([5.0, 1.0]), np.zeros((9, 5)), DEFAULT_SPEC)
    assert hl.shape == (DEFAULT_SPEC.hl_obs_dim,)
    with pytest.raises(ObservationError, match="PEW"):
        hl_observation(scan, np.array([5.0, 1.0]), np.zeros(44), DEFAULT_SPEC)


# The runtime's in-place LL observation must be the training one, bit for bit, on any scan a
# sensor can send: NaN and +-inf beams, sectors with no return at all, beyond and below range.
_RANGE = st.one_of(
    st.floats(-1.0, 8.0, width=32),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, LIDAR.range_min, LIDAR.range_max]),
)


@settings(max_examples=300, deadline=None)
@given(
    ranges=st.lists(_RANGE, min_size=LIDAR.beams, max_size=LIDAR.beams),
    dead_sector=st.integers(-1, LIDAR.policy_beams - 1),
    pose=st.tuples(*[st.floats(-20, 20)] * 2, st.floats(-7, 7)),
    target=st.tuples(*[st.floats(-20, 20)] * 2),
    vw=st.tuples(st.floats(-1, 1), st.floats(-3, 3)),
)
def test_ll_observation_buffer_is_ll_observation(ranges, dead_sector, pose, target, vw):
    r = np.array(ranges, dtype=np.float32)
    group = LIDAR.beams // LIDAR.policy_beams
    if dead_sector >= 0:  # a whole sector without return (fmin of NaN only is NaN)
        r[dead_sector * group : (dead_sector + 1) * group] = np.nan
    buf = LLObservationBuffer(DEFAULT_SPEC)
    clean = clean_ranges(r, LIDAR)
    want = ll_observation(
        clean,
        polar_point(np.array(pose), np.array(target)),
        body_to_wheels(vw[0], vw[1], DEFAULT_SPEC),
        DEFAULT_SPEC,
        cleaned=True,
    )
    assert buf.set_scan(r) == float(clean.min())
    got = buf.set_state(pose, np.array(target), *vw)
    np.testing.assert_array_equal(got, want[None])
    assert got.dtype == np.float32 and got.shape == (1, DEFAULT_SPEC.ll_obs_dim)


def test_ll_observation_buffer_refuses_a_wrong_beam_count():
    with pytest.raises(ObservationError, match="spec expects"):
        LLObservationBuffer(DEFAULT_SPEC).set_scan(np.ones(LIDAR.beams - 1, np.float32))

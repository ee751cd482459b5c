import math

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC
from training.pew.labels import pew_from_views, pew_labels

N = DEFAULT_SPEC.occupancy.cells


def test_empty_window():
    s, d1, d2, _, _ = pew_from_views(np.ones((N, N), np.uint8))
    assert s == pytest.approx(1.0)
    # Uniform over N cells has variance (N^2 - 1) / 12, half the N^2 / 6 scale.
    assert d1 == pytest.approx(0.5, abs=1e-3) and d2 == pytest.approx(0.5, abs=1e-3)


def test_fully_occupied_is_all_zero():
    np.testing.assert_array_equal(pew_from_views(np.zeros((N, N), np.uint8)), 0.0)


def test_corridor_along_x_axis():
    view = np.zeros((N, N), np.uint8)
    view[:, 60:68] = 1  # 8 cells wide, the full length of the forward (i) axis
    s, d1, d2, th1, th2 = pew_from_views(view)
    assert s == pytest.approx(8 / N)
    assert d1 == pytest.approx(0.5, abs=1e-3)  # spread along i like the empty window
    assert d2 == pytest.approx((64 - 1) / 12 / (N * N / 6), rel=1e-3)
    assert th1 == pytest.approx(0.0, abs=1e-6) and th2 == pytest.approx(math.pi / 2)


def test_corridor_along_y_axis():
    view = np.zeros((N, N), np.uint8)
    view[60:68, :] = 1
    _, d1, d2, th1, th2 = pew_from_views(view)
    assert d1 > 10 * d2
    assert th1 == pytest.approx(math.pi / 2) and th2 == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("anti", [False, True])
def test_diagonal_corridor(anti):
    i, j = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    off = (i + j - (N - 1)) if anti else (i - j)
    view = (np.abs(off) <= 2).astype(np.uint8)
    _, d1, d2, th1, _ = pew_from_views(view)
    assert d1 == pytest.approx(1.0, abs=0.02) and d2 < 0.01
    assert th1 == pytest.approx(3 * math.pi / 4 if anti else math.pi / 4, abs=1e-6)


def test_batch_matches_single():
    rng = np.random.default_rng(0)
    views = (rng.random((5, N, N)) < 0.3).astype(np.uint8)
    batch = pew_from_views(views)
    for k in range(5):
        np.testing.assert_allclose(batch[k], pew_from_views(views[k]), atol=1e-6)
    assert ((batch[:, 3:] >= 0) & (batch[:, 3:] < math.pi)).all()


def test_pew_labels_uses_robot_heading_and_blocking():
    """In an x-aligned corridor the principal axis rotates with the robot's heading."""
    spec = DEFAULT_SPEC
    angles = spec.lidar.angle_min + np.arange(spec.lidar.beams) * spec.lidar.angle_increment

    def cast(poses):
        # Corridor |y| < 0.6 along the world x axis, walls infinitely long.
        rel = angles[None, :] + poses[:, 2:3]
        s = np.sin(rel)
        dist_to_wall = np.where(s > 0, 0.6 - poses[:, 1:2], -0.6 - poses[:, 1:2])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = dist_to_wall / s
        return np.where((np.abs(s) > 1e-9) & (r > 0), r, np.inf)

    def blocked(xy):
        return np.abs(xy[:, 1]) >= 0.6

    labels = pew_labels(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2]]), cast, blocked, spec)
    assert labels.shape == (2, 9, 5)
    # Facing along the corridor: subgoals at y = +-0.5 are free, the corridor is along x.
    assert labels[0, :, 0].min() > 0
    np.testing.assert_allclose(labels[0, :, 3], 0.0, atol=1e-6)
    # Facing across it: grid points 1.0 and 1.5 m ahead are in the wall -> all-zero labels.
    np.testing.assert_array_equal(labels[1, 3:], 0.0)
    assert labels[1, 1, 3] == pytest.approx(math.pi / 2, abs=1e-6)

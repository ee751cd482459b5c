"""The training envs' batched LL observation holds to the runtime's definition."""

from __future__ import annotations

import numpy as np
import pytest

from pew_runtime.contract.observation import ll_observation, polar
from pew_runtime.contract.spec import DEFAULT_SPEC
from training.envs.fast_obs import ll_observation_rows


def _scans(rng: np.random.Generator, n: int) -> np.ndarray:
    lidar = DEFAULT_SPEC.lidar
    scans = rng.uniform(0.0, lidar.range_max * 1.3, (n, lidar.beams)).astype(np.float32)
    specials = np.array([np.nan, np.inf, -np.inf, 0.0, lidar.range_min * 0.5], np.float32)
    mask = rng.random(scans.shape) < 0.08
    scans[mask] = rng.choice(specials, mask.sum())
    scans[0, :9] = np.nan  # a whole sector without a return
    scans[1, 9:18] = np.inf
    return scans


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rows_equal_the_runtime_observation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 24
    scans = _scans(rng, n)
    poses = np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.uniform(-4, 4, n)])
    targets = poses[:, :2] + rng.normal(0, 2, (n, 2))
    targets[3] = poses[3, :2]  # a subgoal at the robot: distance 0, bearing atan2(0, 0)
    wheels = rng.normal(0, 5, (n, 2))
    idx = rng.permutation(n)[:17]
    want = ll_observation(scans[idx], polar(poses[idx], targets[idx]), wheels[idx], DEFAULT_SPEC)
    got = ll_observation_rows(scans, poses, targets, wheels, idx, DEFAULT_SPEC)
    assert got.dtype == np.float32 and got.shape == want.shape
    p = DEFAULT_SPEC.lidar.policy_beams
    np.testing.assert_array_equal(got[:, :p], want[:, :p])  # beams: bit for bit
    np.testing.assert_array_equal(got[:, p + 2 :], want[:, p + 2 :])  # wheel speeds
    # distance and bearing: at most one float32 step apart (numpy's cos/sin vs libm's)
    ulps = np.abs(got[:, p : p + 2].view(np.int32) - want[:, p : p + 2].view(np.int32))
    assert ulps.max() <= 1, ulps


def test_an_empty_batch_and_a_wrong_scan_size() -> None:
    z = np.zeros((2, 2))
    scans = np.ones((2, DEFAULT_SPEC.lidar.beams), np.float32)
    empty = ll_observation_rows(scans, np.zeros((2, 3)), z, z, np.array([], int), DEFAULT_SPEC)
    assert empty.shape == (0, DEFAULT_SPEC.ll_obs_dim)
    with pytest.raises(ValueError, match="beams"):
        ll_observation_rows(scans[:, :100], np.zeros((2, 3)), z, z, np.arange(2), DEFAULT_SPEC)

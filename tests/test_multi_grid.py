"""MultiGrid answers exactly what each world's own GridWorldBackend answers."""

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.grid.multi_grid import MultiGrid
from training.worlds.nav_worlds import NavWorld, load_nav_worlds, policy_world_seeds
from training.worlds.stream import StreamConfig, stream_seeds, stream_world


def _poses(navs, rng, per_world):
    where = np.repeat(np.arange(len(navs)), per_world)
    poses = np.concatenate([n.sample_free_poses(rng, per_world, 0.0) for n in navs])
    poses[::3, :2] += rng.normal(0.0, 0.3, (len(poses[::3]), 2))  # some touch or leave
    return where, poses


def _expected(navs, where, poses):
    ranges = np.stack([navs[w].backend.cast(p) for w, p in zip(where, poses, strict=True)])
    hits = np.array(
        [navs[w].backend.collides(p[None, :2])[0] for w, p in zip(where, poses, strict=True)]
    )
    return ranges, hits


def test_multi_grid_matches_each_world_and_follows_a_swap():
    rng = np.random.default_rng(0)
    navs = load_nav_worlds(policy_world_seeds(3), DEFAULT_SPEC)
    grids = MultiGrid([n.backend for n in navs])
    where, poses = _poses(navs, rng, 6)
    order = rng.permutation(len(where))  # robots of different worlds interleaved
    ranges, hits = _expected(navs, where[order], poses[order])
    assert np.array_equal(grids.cast(where[order], poses[order]), ranges)
    assert np.array_equal(grids.collides(where[order], poses[order, :2]), hits)
    assert hits.any() and not hits.all()
    # A larger home replaces world 1: the stack grows, the others are untouched.
    big = NavWorld(
        stream_world(next(stream_seeds(1)), StreamConfig(area_m2=(190.0, 200.0))), DEFAULT_SPEC
    )
    navs[1] = big
    grids.set(1, big.backend)
    where, poses = _poses(navs, rng, 5)
    ranges, hits = _expected(navs, where, poses)
    assert np.array_equal(grids.cast(where, poses), ranges)
    assert np.array_equal(grids.collides(where, poses[:, :2]), hits)


def test_multi_grid_needs_a_world():
    with pytest.raises(ValueError, match="at least one world"):
        MultiGrid([])

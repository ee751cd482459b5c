"""The ray-cast camera against pybullet's TinyRenderer: the same pixels, so the same PEW values.

Issue 14 admits a faster training renderer only if the PEW model's outputs on its images and
on the bridge's images of the same poses agree within 10 % of the model's own error against
the labels. Both are checked here on worlds of the kinds the project meets: a validation home,
a generated home, and a hand-made plan with yawed, low, thin and many small boxes and no outer
wall (so the camera sees past the floor's edge into the void).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC as SPEC
from sim_bridge.bridge.pybullet_sim import PybulletSim
from sim_bridge.grid.raycast_camera import RaycastCamera
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.floorplan import Box, World
from training.envs.perception import (
    OnnxPerception,
    PybulletRenderer,
    RaycastRenderer,
    make_renderer,
)
from training.pew.labels import pew_labels
from training.worlds.nav_worlds import NavWorld

MODELS = Path(__file__).resolve().parents[1] / "models"


def odd_world() -> World:
    """Yawed boxes, a box lower than the camera (seen from above), a thin post, a row of small
    boxes like a ROS map's merged cells, and no outer wall."""
    boxes = [
        Box(2.0, 2.0, 0.6, 0.3, yaw=0.65, height=0.9, color=(0.7, 0.2, 0.2), kind="table"),
        Box(4.2, 1.2, 0.4, 0.4, yaw=-1.1, height=0.25, color=(0.2, 0.6, 0.3), kind="box"),
        Box(3.5, 3.6, 0.03, 0.03, height=2.0, color=(0.1, 0.1, 0.9), kind="pillar"),
        Box(1.0, 4.0, 0.8, 0.05, yaw=math.pi / 2, height=2.5, color=(0.82, 0.82, 0.82)),
    ]
    boxes += [
        Box(0.5 + 0.1 * k, 0.3, 0.05, 0.05, height=2.5, color=(0.45, 0.45, 0.45), kind="unknown")
        for k in range(30)
    ]
    return World(name="odd", seed=None, size_m=(5.5, 5.0), boxes=tuple(boxes))


def poses_in(world: World, n: int, seed: int) -> np.ndarray:
    # Clearance 0.05 m beyond the robot disc: as close to obstacles as the env lets a robot be.
    return NavWorld(world, SPEC).sample_free_poses(np.random.default_rng(seed), n, 0.05)


@pytest.mark.parametrize("name", ["val-00", "seed-4242", "odd"])
def test_images_are_pybullets_pixel_for_pixel(name: str) -> None:
    world = odd_world() if name == "odd" else load_world(name)
    poses = poses_in(world, 16, seed=1)
    fast = RaycastCamera(world, SPEC)(poses)
    with PybulletSim(world, SPEC) as sim:
        reference = []
        for pose in poses:
            sim.reset(tuple(pose))
            reference.append(sim.camera())
    reference = np.stack(reference)
    assert fast.shape == reference.shape and fast.dtype == np.uint8
    same = np.all(fast == reference, axis=-1).mean()
    # Identical on every world measured (a few float ties on an edge may round either way).
    assert same >= 0.999, f"{name}: only {same:.4f} of the pixels match pybullet's"
    # The scenes are not trivial: several colours and some void where there is no wall.
    assert len(np.unique(fast.reshape(-1, 3), axis=0)) >= 5
    if name == "odd":
        assert np.all(fast == 255, axis=-1).any()


def test_pew_outputs_agree_within_a_tenth_of_the_models_error() -> None:
    """The issue's acceptance bound, with the shipped PEW model through onnxruntime."""
    navs = [NavWorld(load_world("val-03"), SPEC), NavWorld(load_world("seed-777"), SPEC)]
    rng = np.random.default_rng(5)
    poses = np.concatenate([nav.sample_free_poses(rng, 20, 0.05) for nav in navs])
    idx = np.repeat(np.arange(len(navs)), 20)
    scans = np.concatenate([navs[w].backend.cast(poses[idx == w]) for w in range(len(navs))])
    labels = np.concatenate(
        [
            pew_labels(poses[idx == w], navs[w].backend.cast, navs[w].is_blocked, SPEC)
            for w in range(len(navs))
        ]
    ).reshape(len(poses), -1)
    out = {}
    for renderer in (RaycastRenderer(navs, SPEC), PybulletRenderer(navs, SPEC)):
        try:
            model = OnnxPerception(MODELS / "pew_lite.onnx", renderer, SPEC)
            out[type(renderer).__name__] = model(idx, poses, scans)
        finally:
            renderer.close()
    fast, bridge = out["RaycastRenderer"], out["PybulletRenderer"]
    model_error = float(np.mean(np.abs(bridge - labels)))
    difference = float(np.mean(np.abs(fast - bridge)))
    assert model_error > 0.01  # the bound below is not vacuous
    assert difference <= 0.1 * model_error, (difference, model_error)


def test_renderer_groups_robots_by_world_and_follows_a_world_swap() -> None:
    navs = [NavWorld(load_world("val-00"), SPEC), NavWorld(odd_world(), SPEC)]
    renderer = make_renderer("raycast", navs, SPEC)
    poses = np.concatenate([poses_in(navs[0].world, 3, 2), poses_in(navs[1].world, 3, 2)])
    idx = np.array([1, 0, 1, 0, 1, 0])
    order = np.array([3, 0, 4, 1, 5, 2])  # poses[order[k]] belongs to world idx[k]
    images = renderer(idx, poses[order])
    for k in range(len(idx)):
        alone = RaycastCamera(navs[idx[k]].world, SPEC).image(tuple(poses[order[k]]))
        assert np.array_equal(images[k], alone)
    assert renderer.renders == 6
    # A streamed slot moves to a fresh home: the same pose now sees the new world.
    before = renderer(np.array([0]), poses[:1])[0]
    renderer.set_world(0, navs[1])
    after = renderer(np.array([0]), poses[:1])[0]
    assert np.array_equal(after, RaycastCamera(navs[1].world, SPEC).image(tuple(poses[0])))
    assert not np.array_equal(before, after)
    with pytest.raises(ValueError, match="unknown camera 'opengl'"):
        make_renderer("opengl", navs, SPEC)

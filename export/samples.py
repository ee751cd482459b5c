"""Inputs for parity checks and int8 calibration: random ones and "real" ones.

Random inputs probe the whole graph, including values no robot produces (observations drawn
1.5x beyond their normalised range, noise images, coin-flip occupancy views).

Real inputs are what the deployed model will see. With a PEW data set (``--data``), its
held-out split (topped up from generated homes when it is smaller than asked). Without one (and
for the policies, whose rollouts do not exist yet), they come from the world library: free robot
poses in generated homes of the train split, the grid lidar's scan from each (with range noise
and a few NaN dropouts, as a real lidar reports), the ray-cast camera's image (the pixels the
bridge renders), the ground-truth PEW labels of that pose (``training.pew.labels``, a realistic
distribution of what a trained PEW model outputs) and every observation vector built with
``pew_runtime.contract.observation`` from that scan, exactly as the runtime builds it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from pew_runtime.contract.models import TensorSpec
from pew_runtime.contract.observation import (
    hl_observation,
    ll_observation,
    occupancy_view,
    policy_beams,
)
from pew_runtime.contract.spec import Spec
from sim_bridge.grid.raycast_camera import RaycastCamera
from sim_bridge.worlds.splits import TRAIN_SEEDS
from training.pew.labels import pew_labels
from training.worlds.nav_worlds import NavWorld

# Homes the samples come from: the train split's far end, where the trainers' fixed worlds and
# the PEW data set's worlds (its first seeds) are not; a few dozen poses per home.
SAMPLE_WORLD_SEEDS = range(TRAIN_SEEDS.stop - 1000, TRAIN_SEEDS.stop)
SCENES_PER_WORLD = 32
CLEARANCE_M = 0.05  # margin around the robot disc for a sampled pose, as the PEW data set's


@dataclass
class Scenes:
    """n plausible robot situations; every array's first axis is the sample."""

    ranges: np.ndarray  # (n, beams) float32, raw as a lidar reports (inf, NaN included)
    rgb: np.ndarray  # (n, H, W, 3) uint8
    occupancy: np.ndarray  # (n, N, N) uint8, from the runtime's occupancy_view
    pew: np.ndarray  # (n, n_grid, 5) float32 ground-truth PEW values
    goal_polar: np.ndarray  # (n, 2) distance m, bearing rad of a free goal in the same home
    subgoal_polar: np.ndarray  # (n, 2) of a nearby subgoal
    wheel_speeds: np.ndarray  # (n, 2) rad/s


def _as_reported(ranges: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A simulated scan as a real lidar reports it: 1 cm range noise and 1 % NaN dropouts
    (no return stays +inf)."""
    noisy = ranges + rng.normal(0.0, 0.01, size=ranges.shape)
    noisy[rng.random(ranges.shape) < 0.01] = np.nan
    return noisy.astype(np.float32)


def _polar(targets: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(n, 2) distance and bearing of world points from robot poses."""
    d = targets - poses[:, :2]
    bearing = np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2]
    return np.column_stack([np.hypot(d[:, 0], d[:, 1]), (bearing + np.pi) % (2 * np.pi) - np.pi])


@lru_cache(maxsize=8)  # every role of one export run draws from the same homes
def plausible_scenes(spec: Spec, n: int, seed: int = 0) -> Scenes:
    """``n`` situations from ``seed``; cached, so treat the arrays as read-only."""
    rng = np.random.default_rng(seed)
    parts: dict[str, list[np.ndarray]] = {"ranges": [], "rgb": [], "pew": [], "goal": []}
    for k, idx in enumerate(np.array_split(np.arange(n), max(1, math.ceil(n / SCENES_PER_WORLD)))):
        world_seed = SAMPLE_WORLD_SEEDS[(seed * 7919 + k) % len(SAMPLE_WORLD_SEEDS)]
        nav = NavWorld.from_seed(world_seed, spec)
        poses = nav.sample_free_poses(rng, len(idx), CLEARANCE_M)
        goals = nav.sample_free_poses(rng, len(idx), CLEARANCE_M)[:, :2]
        parts["ranges"].append(_as_reported(nav.backend.cast(poses), rng))
        parts["rgb"].append(RaycastCamera(nav.world, spec)(poses))
        parts["pew"].append(pew_labels(poses, nav.backend.cast, nav.is_blocked, spec))
        parts["goal"].append(_polar(goals, poses))
    ranges = np.concatenate(parts["ranges"])
    max_w = spec.robot.max_wheel_speed
    return Scenes(
        ranges=ranges,
        rgb=np.concatenate(parts["rgb"]),
        occupancy=occupancy_view(ranges, spec.lidar, spec.occupancy),
        pew=np.concatenate(parts["pew"]).astype(np.float32),
        goal_polar=np.concatenate(parts["goal"]).astype(np.float32),
        subgoal_polar=np.column_stack(
            [rng.uniform(0.05, 2.2, n), rng.uniform(-math.pi, math.pi, n)]
        ).astype(np.float32),
        wheel_speeds=rng.uniform(-max_w, max_w, size=(n, 2)).astype(np.float32),
    )


def real_inputs(
    role: str,
    spec: Spec,
    n: int,
    inputs: list[TensorSpec],
    *,
    seed: int = 1,
    data: Path | None = None,
    offset: int = 0,
) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """(inputs by name, PEW labels or None) for ``n`` realistic samples of a role's model.

    ``seed`` picks the homes and poses; with a data set, ``offset`` skips its first samples
    instead (so calibration and evaluation sets do not overlap).
    """
    if role in ("pew", "rgb-features") and data is not None:
        inputs_, labels = pew_dataset_inputs(role, spec, n, Path(data), offset)
        short = n - len(next(iter(inputs_.values())))
        if short <= 0:
            return inputs_, labels
        # A small held-out split still gets n checks: top up from generated homes.
        extra, extra_labels = real_inputs(role, spec, short, inputs, seed=seed)
        merged = {k: np.concatenate([v, extra[k]]) for k, v in inputs_.items()}
        both = None if labels is None else np.concatenate([labels, extra_labels])
        return merged, both
    scenes = plausible_scenes(spec, n, seed)
    if role == "pew":
        return {"rgb": scenes.rgb, "occupancy": scenes.occupancy}, scenes.pew
    if role == "rgb-features":
        return {"rgb": scenes.rgb}, None
    if role == "ll":
        obs = ll_observation(scenes.ranges, scenes.subgoal_polar, scenes.wheel_speeds, spec)
    elif role == "ddpg-flat":  # the flat baseline steers to the final goal instead
        obs = ll_observation(scenes.ranges, scenes.goal_polar, scenes.wheel_speeds, spec)
    elif role == "hl":
        obs = hl_observation(scenes.ranges, scenes.goal_polar, scenes.pew, spec)
    elif role in ("hl-lidar", "ddqn-discrete"):
        obs = np.concatenate([policy_beams(scenes.ranges, spec.lidar), scenes.goal_polar], -1)
    elif role == "hl-lidar-rgb":
        # No PEW checkpoint is tied to this one: half-normal stand-ins for ReLU-then-pooled
        # ResNet features, at the width the network takes.
        n_feat = int(inputs[0].shape[1]) - spec.lidar.policy_beams - 2
        feat = np.abs(np.random.default_rng(seed).normal(0.0, 0.5, size=(n, n_feat)))
        beams = policy_beams(scenes.ranges, spec.lidar)
        obs = np.concatenate([beams, scenes.goal_polar, feat.astype(np.float32)], -1)
    else:
        raise ValueError(f"no real inputs for role {role!r}")
    return {"obs": obs.astype(np.float32)}, None


def pew_dataset_inputs(
    role: str, spec: Spec, n: int, data: Path, offset: int = 0
) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Held-out samples ``offset .. offset + n`` of a PEW data set made for the same spec
    (fewer, possibly none, when the split is smaller)."""
    from training.pew.dataset import load_split, read_manifest

    data_spec = Spec.from_dict(read_manifest(data)["spec"])
    diffs = spec.differences(data_spec)
    if diffs:
        raise ValueError(f"PEW data set {data} was made for another spec: {'; '.join(diffs)}")
    split = load_split(data, "val", limit=offset + n)
    index = np.arange(min(offset, len(split)), len(split))
    if role == "rgb-features":
        return {"rgb": split.rgb[index]}, None
    return {"rgb": split.rgb[index], "occupancy": split.occupancy(index)}, split.labels[index]


def random_inputs(
    inputs: list[TensorSpec], n: int, *, seed: int = 0, obs_scale: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Random inputs of the graph's concrete shapes (batch ``n``)."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for t in inputs:
        shape = (n, *(int(d) for d in t.shape[1:]))
        if t.name == "occupancy":
            out[t.name] = rng.integers(0, 2, size=shape, dtype=np.uint8)
        elif t.dtype == "uint8":
            out[t.name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            x = rng.uniform(-1.5, 1.5, size=shape)
            if obs_scale is not None:  # the network multiplies by scale; undo it
                x = x / obs_scale
            out[t.name] = x.astype(np.float32)
    return out


def batches(inputs: dict[str, np.ndarray], size: int) -> list[dict[str, np.ndarray]]:
    n = len(next(iter(inputs.values())))
    return [{k: v[i : i + size] for k, v in inputs.items()} for i in range(0, n, size)]

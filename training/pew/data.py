"""PEW data set generation: ``pew-nav train pew-data``.

Each sample is a random collision-free robot pose in a training world with
* the robot's RGB image (pybullet TinyRenderer's pixels, as the bridge renders them, from
  :mod:`sim_bridge.grid.raycast_camera`),
* its own occupancy view, from the pybullet lidar scan (what the robot will see), and
* the 9x5 PEW labels, from the fast grid lidar cast at each subgoal (paper section III-A).

Held-out samples come from worlds no training sample saw. Shards are seeded by
``(seed, world seed, shard index)``, so a resumed run produces the same data as an
uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from pew_runtime.contract.observation import occupancy_view
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.bridge.pybullet_sim import PybulletSim
from sim_bridge.grid.raycast_camera import RaycastCamera
from sim_bridge.worlds.splits import TRAIN_SEEDS, VAL_SEEDS
from training.pew.dataset import (
    MANIFEST,
    pack_views,
    read_manifest,
    write_manifest,
    write_shard,
)
from training.pew.labels import pew_labels
from training.worlds.nav_worlds import NavWorld


@dataclass
class PewDataConfig:
    out: str = "data/pew"
    samples: int = 40000  # training samples (the paper: 40,000 from 8 worlds)
    worlds: int = 40  # more worlds than the paper: procedural homes are cheap, diversity is not
    val_samples: int = 4000
    val_worlds: int = 8
    shard_size: int = 500
    seed: int = 0
    # Training worlds are the first seeds of the train split; held-out worlds come from the val
    # split's seed range (its far end, 999000: the same worlds as before the splits existed, so
    # the shipped data set and PEW model keep their meaning), where no trainer draws.
    first_world_seed: int = TRAIN_SEEDS.start
    first_val_world_seed: int = VAL_SEEDS.stop - 1000
    clearance: float = 0.05  # extra margin around the robot disc for a sampled pose

    def __post_init__(self) -> None:
        for name in ("samples", "worlds", "val_samples", "val_worlds", "shard_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name, split in (("first_world_seed", TRAIN_SEEDS), ("first_val_world_seed", VAL_SEEDS)):
            last = getattr(self, name) + (self.worlds if split is TRAIN_SEEDS else self.val_worlds)
            if getattr(self, name) not in split or last - 1 not in split:
                raise ValueError(
                    f"{name} {getattr(self, name)}: its worlds must lie in the "
                    f"{'train' if split is TRAIN_SEEDS else 'val'} seed range "
                    f"{split.start}..{split.stop - 1}"
                )
        train = set(range(self.first_world_seed, self.first_world_seed + self.worlds))
        val = set(range(self.first_val_world_seed, self.first_val_world_seed + self.val_worlds))
        if train & val:
            raise ValueError("training and held-out worlds overlap; move first_val_world_seed")


DATA_PRESETS: dict[str, dict[str, Any]] = {
    "ci": dict(samples=120, worlds=2, val_samples=40, val_worlds=1, shard_size=40),
    "default": {},
    "paper": dict(samples=40000, worlds=8, val_samples=4000, val_worlds=4),
}


@dataclass(frozen=True)
class ShardPlan:
    split: str
    world_seed: int
    index: int  # shard index within this world
    count: int

    @property
    def file(self) -> str:
        return f"{self.split}-w{self.world_seed}-{self.index:03d}.npz"


def plan_shards(cfg: PewDataConfig) -> list[ShardPlan]:
    plans = []
    for split, total, n_worlds, first in (
        ("train", cfg.samples, cfg.worlds, cfg.first_world_seed),
        ("val", cfg.val_samples, cfg.val_worlds, cfg.first_val_world_seed),
    ):
        per_world = [total // n_worlds + (k < total % n_worlds) for k in range(n_worlds)]
        for k, n in enumerate(per_world):
            for index, start in enumerate(range(0, n, cfg.shard_size)):
                plans.append(ShardPlan(split, first + k, index, min(cfg.shard_size, n - start)))
    return plans


class WorldSampler:
    """Everything needed to make samples in one world, built once per world."""

    def __init__(self, world_seed: int, spec: Spec) -> None:
        self.nav = NavWorld.from_seed(world_seed, spec)
        self.world = self.nav.world
        self.spec = spec
        self.sim = PybulletSim(self.world, spec)
        # The training env's camera: pybullet's TinyRenderer pixels at a few percent of the cost.
        self.camera = RaycastCamera(self.world, spec)

    def close(self) -> None:
        self.sim.close()

    def make(self, rng: np.random.Generator, n: int, clearance: float) -> dict[str, np.ndarray]:
        spec = self.spec
        poses = self.nav.sample_free_poses(rng, n, clearance)
        rgb = self.camera(poses)
        scans = np.empty((n, spec.lidar.beams), dtype=np.float32)
        for k, pose in enumerate(poses):
            self.sim.reset(tuple(pose))
            scans[k] = self.sim.scan()
        views = occupancy_view(scans, spec.lidar, spec.occupancy)
        labels = pew_labels(poses, self.nav.backend.cast, self.nav.is_blocked, spec)
        return {
            "rgb": rgb,
            "occupancy": pack_views(views),
            "labels": labels,
            "poses": poses.astype(np.float32),
            "world_seed": np.full(n, self.world.seed, dtype=np.int64),
        }


_WORKER_SAMPLER: WorldSampler | None = None


def shard_arrays(job: tuple[str, dict, ShardPlan, int, float]) -> dict[str, np.ndarray]:
    """Worker: make one shard's arrays, keeping the last world's sampler between calls."""
    global _WORKER_SAMPLER
    _, spec_dict, plan, seed, clearance = job
    if _WORKER_SAMPLER is None or _WORKER_SAMPLER.world.seed != plan.world_seed:
        if _WORKER_SAMPLER is not None:
            _WORKER_SAMPLER.close()
        _WORKER_SAMPLER = WorldSampler(plan.world_seed, Spec.from_dict(spec_dict))
    rng = np.random.default_rng([seed, plan.world_seed, plan.index])
    return _WORKER_SAMPLER.make(rng, plan.count, clearance)


def _make_shard(job: tuple[str, dict, ShardPlan, int, float]) -> ShardPlan:
    """Worker: make and write one shard."""
    write_shard(Path(job[0]) / job[2].file, **shard_arrays(job))
    return job[2]


# One shard to make: (data set directory, spec dict, plan, seed, clearance), as shard_arrays
# takes it.
Job = tuple[str, dict, ShardPlan, int, float]
# Makes and writes the shards of the jobs it is given, yielding each plan once its shard is
# written (in any order): ``training.cluster.pew_data.make_shards`` on Ray.
ShardMaker = Callable[[list[Job]], Iterable[ShardPlan]]


def generate(
    cfg: PewDataConfig,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    workers: int = 1,
    make_shards: ShardMaker | None = None,
) -> Path:
    """Generate (or finish) the data set described by ``cfg``; returns its directory.

    ``workers`` > 1 makes shards in that many processes; ``make_shards`` makes them instead
    (the CLI passes ``training.cluster.pew_data.make_shards`` for ``--ray``, as Ray tasks).
    The data are the same either way, since each shard is seeded by itself.
    """
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    config = dataclasses.asdict(cfg)
    if (root / MANIFEST).exists():
        manifest = read_manifest(root)
        if manifest["config"] != config or Spec.from_dict(manifest["spec"]) != spec:
            raise ValueError(
                f"{root} holds a data set made with another config or spec; choose a new --out"
            )
    else:
        manifest = {"spec": spec.to_dict(), "config": config, "shards": [], "counts": {}}
    done = {s["file"] for s in manifest["shards"]}
    plans = plan_shards(cfg)
    order = {p.file: k for k, p in enumerate(plans)}
    todo = [p for p in plans if p.file not in done or not (root / p.file).exists()]
    jobs = [(str(root), spec.to_dict(), p, cfg.seed, cfg.clearance) for p in todo]
    bar = tqdm(
        total=sum(p.count for p in todo),
        desc="pew-data",
        unit="sample",
        disable=not progress,
        mininterval=2.0,
    )
    t0, made = time.perf_counter(), 0

    def record(plan: ShardPlan) -> None:
        nonlocal made
        manifest["shards"] = [s for s in manifest["shards"] if s["file"] != plan.file]
        manifest["shards"].append(dataclasses.asdict(plan) | {"file": plan.file})
        # Plan order, whatever order shards finish in: the same manifest from any schedule.
        manifest["shards"].sort(key=lambda s: order.get(s["file"], len(order)))
        manifest["counts"] = {
            split: sum(s["count"] for s in manifest["shards"] if s["split"] == split)
            for split in ("train", "val")
        }
        write_manifest(root, manifest)
        made += plan.count
        bar.update(plan.count)
        bar.set_postfix(rate=f"{made / (time.perf_counter() - t0):.0f}/s")

    global _WORKER_SAMPLER
    try:
        if make_shards is not None:
            for plan in make_shards(jobs):
                record(plan)
        elif workers > 1:
            # spawn, not fork: pybullet and numba state must not be shared across processes.
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                for plan in pool.imap(_make_shard, jobs):
                    record(plan)
        else:
            for job in jobs:
                record(_make_shard(job))
    finally:
        bar.close()
        if _WORKER_SAMPLER is not None:
            _WORKER_SAMPLER.close()
            _WORKER_SAMPLER = None
    return root

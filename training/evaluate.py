"""The paper's evaluation (IV-B): success by start-goal distance on held-out worlds.

A fixed, seeded episode set (the same start/goal pairs for every method, all reachable) per
world x distance bin; per method x world x bin: success rate with a 95% Wilson interval,
collision and timeout rates, SPL (with the geodesic shortest path), mean path length and time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from pew_runtime.spec import DEFAULT_SPEC, Spec
from sim_bridge.world import WorldMap, load_world, sample_start_goal
from training.checkpoint import load_checkpoint
from training.flat_env import FlatEnvConfig, FlatNavVecEnv
from training.hl_env import HLEnvConfig, HLVecEnv, Task
from training.methods import FLAT_METHODS, HL_METHODS, actor_policy
from training.nav_worlds import NavWorld
from training.perception import NoPerception, model_perception

# Where each method's checkpoints live inside the models directory.
CHECKPOINTS = {
    "pew-hrl": {"policy": "pew_hrl.pt", "ll": "ll.pt", "pew": "pew_lite.pt"},
    "hl-lidar": {"policy": "hl_lidar.pt", "ll": "ll.pt"},
    "hl-lidar-rgb": {"policy": "hl_lidar_rgb.pt", "ll": "ll.pt", "pew": "pew_lite.pt"},
    "ddpg-flat": {"policy": "ddpg_flat.pt"},
    "ddqn-discrete": {"policy": "ddqn_discrete.pt"},
}


@dataclass
class EvalConfig:
    methods: tuple[str, ...] = ("pew-hrl", "ddpg-flat", "ddqn-discrete")
    worlds: tuple[str, ...] = ("test-a", "test-b", "test-c")
    bins: tuple[tuple[float, float], ...] = ((2.0, 5.0), (5.0, 8.0), (8.0, 10.0))
    episodes: int = 100
    seed: int = 0
    models: str = "models"
    episode_time_s: float = 120.0
    n_envs: int = 16
    extra: dict[str, Any] = field(default_factory=dict)


def parse_bins(text: str) -> tuple[tuple[float, float], ...]:
    out = []
    for part in text.split(","):
        try:
            lo, hi = (float(v) for v in part.split("-"))
        except ValueError:
            raise ValueError(
                f"bad distance bin {part!r}: expected LOW-HIGH in metres, e.g. 2-5"
            ) from None
        if not 0 <= lo < hi:
            raise ValueError(f"bad distance bin {part!r}: need 0 <= LOW < HIGH")
        out.append((lo, hi))
    return tuple(out)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def episode_set(
    cfg: EvalConfig, spec: Spec
) -> tuple[list[NavWorld], dict[tuple[int, int], list[Task]]]:
    """The fixed tasks per (world index, bin index): seeded by (seed, world, bin) alone, so
    adding a method or a world never changes the other cells' episodes."""
    worlds = [NavWorld(load_world(w), spec) for w in cfg.worlds]
    tasks: dict[tuple[int, int], list[Task]] = {}
    for wi, nav in enumerate(worlds):
        wmap = WorldMap(nav.world, spec.robot.body_radius)
        for bi, band in enumerate(cfg.bins):
            rng = np.random.default_rng([cfg.seed, wi, bi])
            pairs = sample_start_goal(wmap, rng, band, n=cfg.episodes)
            tasks[(wi, bi)] = [Task(wi, (*p.start, p.yaw), p.goal, p.geodesic) for p in pairs]
    return worlds, tasks


def _q_policy(path: Path) -> Any:
    net, _, _ = load_checkpoint(path)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        return net(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).argmax(1).numpy()

    return act


def _checkpoint(models: Path, method: str, part: str) -> Path:
    path = models / CHECKPOINTS[method][part]
    if not path.exists():
        raise FileNotFoundError(f"{method} needs {path} (train it with 'pew-nav train ...')")
    return path


def make_env(method: str, cfg: EvalConfig, worlds: list[NavWorld], spec: Spec) -> tuple[Any, Any]:
    """(env, greedy policy) for one method on the evaluation worlds."""
    models = Path(cfg.models)
    policy_path = _checkpoint(models, method, "policy")
    if method in FLAT_METHODS:
        env_cfg = FlatEnvConfig(
            n_envs=cfg.n_envs,
            world_seeds=(),
            action_mode=FLAT_METHODS[method],
            episode_time_s=cfg.episode_time_s,
        )
        env = FlatNavVecEnv(env_cfg, spec, worlds=worlds)
        policy = actor_policy(policy_path) if method == "ddpg-flat" else _q_policy(policy_path)
        return env, policy
    _, state = HL_METHODS[method]
    perception: Any = NoPerception()
    if state in ("pew", "lidar-rgb"):
        pew_path = _checkpoint(models, method, "pew")
        # The exported model when it is there: what the robot runs, and 2.5-3.9x faster
        # than torch eager (perception.py).
        onnx_path = pew_path.with_suffix(".onnx" if state == "pew" else ".rgb-features.onnx")
        source = onnx_path if onnx_path.exists() else pew_path
        perception = model_perception(state, source, worlds, spec)
    env_cfg = HLEnvConfig(n_envs=cfg.n_envs, world_seeds=(), episode_time_s=cfg.episode_time_s)
    ll = actor_policy(_checkpoint(models, method, "ll"))
    env = HLVecEnv(env_cfg, ll, perception, spec, worlds=worlds)
    return env, _q_policy(policy_path)


def run_tasks(env: Any, policy: Any, tasks: Sequence[Task], bar: tqdm | None = None) -> list[dict]:
    """Run every task once, greedily; returns the episode records in task order.

    The env hands tasks to slots in order (all slots at reset, then each finished slot in index
    order), so following the same order tells which task each record belongs to.
    """
    n_slots = env.cfg.n_envs
    records: list[dict | None] = [None] * len(tasks)
    slot_task: list[int | None] = [k if k < len(tasks) else None for k in range(n_slots)]
    next_task = min(n_slots, len(tasks))
    obs = env.reset(tasks=list(tasks))
    while any(r is None for r in records):
        obs, _, _, _, info = env.step(policy(obs))
        for k, rec in zip(info.get("done_idx", []), info.get("episodes", []), strict=True):
            records[slot_task[k]] = rec  # type: ignore[index]
            if bar is not None:
                bar.update(1)
            slot_task[k] = next_task if next_task < len(tasks) else None
            next_task += 1
    return records  # type: ignore[return-value]


def summarise(records: list[dict]) -> dict[str, Any]:
    n = len(records)
    success = [r["outcome"] == "arrived" for r in records]
    wins = int(sum(success))
    spl = [
        s * r["geodesic_m"] / max(r["path_length_m"], r["geodesic_m"])
        for s, r in zip(success, records, strict=True)
    ]
    return {
        "episodes": n,
        "success_rate": wins / n if n else math.nan,
        "success_ci95": list(wilson_interval(wins, n)),
        "collision_rate": sum(r["outcome"] == "collision" for r in records) / n if n else math.nan,
        "timeout_rate": sum(r["outcome"] == "timeout" for r in records) / n if n else math.nan,
        "spl": float(np.mean(spl)) if n else math.nan,
        "mean_path_length_m": float(np.mean([r["path_length_m"] for r in records]))
        if n
        else math.nan,
        "mean_time_s": float(np.mean([r["time_s"] for r in records])) if n else math.nan,
    }


def evaluate(
    cfg: EvalConfig, spec: Spec = DEFAULT_SPEC, progress: bool = True
) -> tuple[dict[str, Any], dict[tuple[str, int, int], list[dict]]]:
    """(report with ``results`` and ``config``, raw episode records per cell)."""
    worlds, tasks = episode_set(cfg, spec)
    total = len(cfg.methods) * sum(len(t) for t in tasks.values())
    bar = tqdm(total=total, desc="eval", unit="episode", disable=not progress, mininterval=2.0)
    results, raw = [], {}
    for method in cfg.methods:
        env, policy = make_env(method, cfg, worlds, spec)
        for (wi, bi), cell_tasks in tasks.items():
            bar.set_postfix(method=method, world=cfg.worlds[wi])
            records = run_tasks(env, policy, cell_tasks, bar)
            raw[(method, wi, bi)] = records
            lo, hi = cfg.bins[bi]
            results.append(
                {
                    "method": method,
                    "world": cfg.worlds[wi],
                    "bin": f"{lo:g}-{hi:g}",
                    **summarise(records),
                }
            )
        perception = getattr(env, "perception", None)
        if perception is not None and hasattr(perception, "renderer"):
            perception.renderer.close()
    bar.close()
    return {"results": results, "config": report_config(cfg, spec)}, raw


def report_config(cfg: EvalConfig, spec: Spec) -> dict[str, Any]:
    """The report's ``config``: what defines the episode set and the models evaluated."""
    return {
        "methods": list(cfg.methods),
        "worlds": list(cfg.worlds),
        "bins": [list(b) for b in cfg.bins],
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "models": cfg.models,
        "episode_time_s": cfg.episode_time_s,
        "spec": spec.to_dict(),
    }

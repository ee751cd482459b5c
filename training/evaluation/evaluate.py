"""The paper's evaluation (IV-B), under the project's protocol (``docs/results.md``, "Protocol").

Every method runs the same fixed episodes per world entry x distance bin
(``training.envs.episodes``:
keyed by world identity, all reachable). Per cell: success with a 95 % Wilson interval,
collision and timeout rates, SPL, SCT, path length, time, the HL's behaviour counts, and every
episode's record, so any two methods can be compared episode by episode (``eval_stats``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from pew_runtime.contract.navigation import (
    VisitMemory,
    greedy_allowed,
    grid_points,
    turn_back_mask,
    visit_penalised,
)
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import named_actuation
from sim_bridge.worlds.splits import expand_entries
from training.envs.base import Task
from training.envs.episodes import TIMEOUT_CAUSES, EpisodeSet, build_episode_set, episode_record
from training.envs.flat import FlatEnvConfig, FlatNavVecEnv
from training.envs.hl import HLEnvConfig, HLVecEnv, check_collision_margin
from training.envs.perception import NoPerception, PewLabelPerception, model_perception
from training.methods import FLAT_METHODS, HL_METHODS, actor_policy, shielded_policy
from training.nets.checkpoint import load_checkpoint, read_checkpoint
from training.threads import threads
from training.worlds.nav_worlds import NavWorld

# Where each method's checkpoints live inside the models directory.
CHECKPOINTS = {
    "pew-hrl": {"policy": "pew_hrl.pt", "ll": "ll.pt", "pew": "pew_lite.pt"},
    "hl-lidar": {"policy": "hl_lidar.pt", "ll": "ll.pt"},
    "hl-lidar-rgb": {"policy": "hl_lidar_rgb.pt", "ll": "ll.pt", "pew": "pew_lite.pt"},
    "ddpg-flat": {"policy": "ddpg_flat.pt"},
    "ddqn-discrete": {"policy": "ddqn_discrete.pt"},
    "hl-oracle": {"policy": "hl_oracle.pt", "ll": "ll.pt"},  # ground-truth PEW: experiment only
    "dwa": {},  # classical: no checkpoint, parameters from --dwa-config (pew_runtime.contract.dwa)
}
METRICS = ("success_rate", "collision_rate", "timeout_rate", "spl", "sct")
# ``METHOD+shield`` is a row of METHOD with the safety layer on, as the runtime deploys it by
# default (its LL's, or the flat DDPG's, wheel commands pass DWA's check against the scan).
SHIELD_SUFFIX = "+shield"
SHIELDABLE = ("pew-hrl", "hl-lidar", "hl-lidar-rgb", "hl-oracle", "ddpg-flat")


def split_method(name: str) -> tuple[str, bool]:
    """(the method, whether its row runs with the safety layer) of a method name."""
    if name.endswith(SHIELD_SUFFIX):
        return name[: -len(SHIELD_SUFFIX)], True
    return name, False


def is_known_method(name: str) -> bool:
    base, shielded = split_method(name)
    return base in CHECKPOINTS and (not shielded or base in SHIELDABLE)


# How the HL methods' LL and subgoal loop run (EvalConfig.ll_loop, --ll-loop).
LL_LOOPS = ("python", "compiled")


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
    # Several model directories of one method's training seeds: method -> directories.
    model_seeds: dict[str, tuple[str, ...]] = field(default_factory=dict)
    dwa: dict[str, Any] = field(default_factory=dict)  # DWAConfig fields
    # Batch-16 MLPs gain nothing from a second torch thread, and on a shared machine two
    # threads ran ~10x slower than one (0.81 vs 7.98 episodes/s, benchmarks/bench_ray.py);
    # the trainers run one thread for the same reason.
    torch_threads: int = 1
    # HL methods: no rotation right after one the other way (navigation.turn_back_mask)
    no_turn_back: bool = False
    # HL methods: lower each grid subgoal's Q by this weight for the places already visited
    # (pew_runtime.contract.navigation.visit_penalised); 0 = the paper's memoryless HL.
    visit_memory: float = 0.0
    # > 0: a collision already this near an occupied cell (HLEnvConfig.collision_margin_m)
    collision_margin_m: float = 0.0
    # in-process: how wheel commands become motion (sim_bridge.grid.actuation.ACTUATIONS)
    actuation: str = "ideal"
    # LL-driven methods (the HLs' LL, ddpg-flat): DWA's admissibility check filters every
    # wheel command (pew_runtime.contract.dwa.DWAController.shield; parameters from cfg.dwa)
    shield: bool = False
    # HL methods' subgoal loop: "python" (the numpy LL, the env's tick loop: every figure in
    # docs/results.md) or "compiled" (CompiledMLP and training.envs.hl_rollout, as training runs it)
    ll_loop: str = "python"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.worlds = expand_entries(self.worlds)
        check_collision_margin(self.collision_margin_m)
        named_actuation(self.actuation)
        if self.ll_loop not in LL_LOOPS:
            raise ValueError(f"ll_loop must be one of {', '.join(LL_LOOPS)}, got {self.ll_loop!r}")
        if self.ll_loop == "compiled" and self.shield:
            raise ValueError(
                "the compiled subgoal loop runs no shield (--shield needs --ll-loop python)"
            )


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


def episode_set(cfg: EvalConfig, spec: Spec) -> tuple[list[NavWorld], EpisodeSet]:
    """The fixed episodes of ``cfg`` (``training.envs.episodes``) and their worlds, ready to
    drive."""
    eps = build_episode_set(cfg.worlds, cfg.bins, cfg.episodes, cfg.seed, spec)
    return [NavWorld(w, spec) for w in eps.worlds], eps


def cell_tasks(eps: EpisodeSet, cell: tuple[int, int]) -> list[Task]:
    return [Task(e.world, e.start, e.goal, e.geodesic) for e in eps.cells[cell]]


def _masked_q_policy(path: Path, env: HLVecEnv, spec: Spec) -> Any:
    """Greedy over the actions ``navigation.turn_back_mask`` allows after each slot's last one."""
    net, _, _ = load_checkpoint(path)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        q = net(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).numpy()
        return greedy_allowed(q, env.last_action, spec)

    return act


def _memory_q_policy(path: Path, env: HLVecEnv, spec: Spec, weight: float, rule: bool) -> Any:
    """Greedy over Q values lowered for the places each slot's robot has visited this episode
    (``visit_penalised``), after the turn-back rule's mask when ``rule``. Each slot's memory
    follows its trajectory (one position per control tick) and starts anew with its episode."""
    net, _, _ = load_checkpoint(path)
    n = env.cfg.n_envs
    memories = [VisitMemory() for _ in range(n)]
    followed: list[tuple[int, int]] = [(-1, 0)] * n  # (id of the trajectory list, positions read)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        q = net(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).numpy()
        if rule:
            q = np.where(turn_back_mask(env.last_action, spec), q, -np.inf)
        actions = np.empty(len(q), dtype=np.int64)
        for k in range(len(q)):
            trajectory, memory = env.trajectories[k], memories[k]
            ident, read = followed[k]
            if ident != id(trajectory) or read > len(trajectory):
                memory.reset()
                read = 0
            for x, y in trajectory[read:]:
                memory.add(x, y)
            followed[k] = (id(trajectory), len(trajectory))
            row = q[k]
            allowed = np.isfinite(row)
            entries = memory.entries(grid_points(env.poses[k], spec))
            scored = visit_penalised(
                np.where(allowed, row, row[allowed].min()), entries, weight, spec
            )
            actions[k] = int(np.where(allowed, scored, -np.inf).argmax())
        return actions

    return act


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


def dwa_policy(spec: Spec, params: dict[str, Any]) -> Any:
    """The DWA controller as a flat continuous policy: LL observations -> actions in [-1, 1]."""
    from pew_runtime.contract.dwa import DWAConfig, DWAController

    ctrl = DWAController(spec, DWAConfig.from_dict(params))
    return lambda obs: ctrl.wheels(obs) / spec.robot.max_wheel_speed


def make_env(
    method: str,
    cfg: EvalConfig,
    worlds: list[NavWorld],
    spec: Spec,
    models: Path | None = None,
) -> tuple[Any, Any]:
    """(env, greedy policy) for one method on the evaluation worlds (``METHOD+shield``: METHOD
    with the safety layer)."""
    models = Path(cfg.models) if models is None else Path(models)
    method, shielded = split_method(method)
    if shielded:
        cfg = dataclasses.replace(cfg, shield=True)
    if method == "dwa":
        env_cfg = FlatEnvConfig(
            n_envs=cfg.n_envs,
            world_seeds=(),
            action_mode="continuous",
            episode_time_s=cfg.episode_time_s,
            collision_margin_m=cfg.collision_margin_m,
            actuation=named_actuation(cfg.actuation),
        )
        return FlatNavVecEnv(env_cfg, spec, worlds=worlds), dwa_policy(spec, cfg.dwa)
    policy_path = _checkpoint(models, method, "policy")
    if method in FLAT_METHODS:
        env_cfg = FlatEnvConfig(
            n_envs=cfg.n_envs,
            world_seeds=(),
            action_mode=FLAT_METHODS[method],
            episode_time_s=cfg.episode_time_s,
            collision_margin_m=cfg.collision_margin_m,
            actuation=named_actuation(cfg.actuation),
        )
        env = FlatNavVecEnv(env_cfg, spec, worlds=worlds)
        if method != "ddpg-flat":
            return env, _q_policy(policy_path)
        policy = actor_policy(policy_path)
        return env, shielded_policy(policy, spec, cfg.dwa) if cfg.shield else policy
    _, state = HL_METHODS[method]
    perception: Any = NoPerception()
    if state == "pew-labels":
        perception = PewLabelPerception(worlds, spec)
    elif state in ("pew", "lidar-rgb"):
        pew_path = _checkpoint(models, method, "pew")
        # The exported model when it is there: what the robot runs, and 2.5-3.9x faster
        # than torch eager (perception.py).
        onnx_path = pew_path.with_suffix(".onnx" if state == "pew" else ".rgb-features.onnx")
        source = onnx_path if onnx_path.exists() else pew_path
        perception = model_perception(state, source, worlds, spec)
    env_cfg = HLEnvConfig(
        n_envs=cfg.n_envs,
        world_seeds=(),
        episode_time_s=cfg.episode_time_s,
        collision_margin_m=cfg.collision_margin_m,
        actuation=named_actuation(cfg.actuation),
    )
    ll = actor_policy(_checkpoint(models, method, "ll"), compiled=cfg.ll_loop == "compiled")
    if cfg.shield:
        ll = shielded_policy(ll, spec, cfg.dwa)
    env = HLVecEnv(env_cfg, ll, perception, spec, worlds=worlds)
    # A policy trained under the rule acts under it (its checkpoint's config says so).
    trained_with_rule = read_checkpoint(policy_path).get("config", {}).get("no_turn_back", False)
    if cfg.visit_memory > 0:
        rule = cfg.no_turn_back or trained_with_rule
        return env, _memory_q_policy(policy_path, env, spec, cfg.visit_memory, rule)
    if cfg.no_turn_back or trained_with_rule:
        return env, _masked_q_policy(policy_path, env, spec)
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


BEHAVIOUR = ("decisions", "rotation_decisions", "turn_reversals", "abandoned_subgoals")
# How much episodes went round in circles (training.envs.episodes.looping_measures).
LOOPING = ("cell_revisits", "backward_subgoals", "time_since_best_s")


def summarise(records: list[dict], spec: Spec = DEFAULT_SPEC) -> dict[str, Any]:
    """A cell's figures from its episode records.

    SCT (success weighted by completion time, Yokoyama et al. 2021): success x T_lb / max(T,
    T_lb) with T_lb the geodesic at the robot's top speed, so a method that arrives the long
    way round, or slowly, scores below one even when SPL does not see it.
    """
    n = len(records)
    if not n:
        return {"n": 0, **{k: math.nan for k in METRICS}}
    success = [r["outcome"] == "arrived" for r in records]
    wins = int(sum(success))
    v_top = spec.robot.max_linear_speed
    spl = [
        s * r["geodesic_m"] / max(r["path_length_m"], r["geodesic_m"])
        for s, r in zip(success, records, strict=True)
    ]
    sct = [
        s * (r["geodesic_m"] / v_top) / max(r["time_s"], r["geodesic_m"] / v_top)
        for s, r in zip(success, records, strict=True)
    ]
    out: dict[str, Any] = {
        "n": n,
        "success_rate": wins / n,
        "success_ci95": list(wilson_interval(wins, n)),
        "collision_rate": sum(r["outcome"] == "collision" for r in records) / n,
        "timeout_rate": sum(r["outcome"] == "timeout" for r in records) / n,
        "spl": float(np.mean(spl)),
        "sct": float(np.mean(sct)),
        "mean_path_length_m": float(np.mean([r["path_length_m"] for r in records])),
        "mean_time_s": float(np.mean([r["time_s"] for r in records])),
    }
    for key in (*BEHAVIOUR, *LOOPING):
        values = [r[key] for r in records if r.get(key) is not None]
        if len(values) == n:
            out[f"mean_{key}"] = float(np.mean(values))
    causes = [r["timeout_cause"] for r in records if "timeout_cause" in r]
    if causes:
        out["timeout_causes"] = {c: causes.count(c) for c in TIMEOUT_CAUSES if c in causes}
    return out


def result_row(
    method: str,
    world: str,
    band: tuple[float, float],
    episodes: list[dict],
    spec: Spec = DEFAULT_SPEC,
    **extra: Any,
) -> dict[str, Any]:
    """One results row: the cell, its figures and its episode records (in-process and through
    the runtime alike)."""
    lo, hi = band
    return {
        "method": method,
        "world": world,
        "bin": f"{lo:g}-{hi:g}",
        **extra,
        **summarise(episodes, spec),
        "episodes": episodes,
    }


def cell_row(
    cfg: EvalConfig,
    eps: EpisodeSet,
    method: str,
    cell: tuple[int, int],
    records: list[dict],
    spec: Spec = DEFAULT_SPEC,
    *,
    seed_index: int | None = None,
    models: Path | str | None = None,
) -> dict[str, Any]:
    """The results row of one (entry, bin) cell from its raw run records, in task order: the
    one builder for in-process, Ray and through-the-runtime evaluation, so their rows have the
    same fields. Labels each raw record with its world's name (what draw_trajectories loads);
    an extra training seed adds ``model_seed`` and ``models`` to the row."""
    ei, bi = cell
    episodes = eps.cells[cell]
    for e, r in zip(episodes, records, strict=True):
        r["world_name"] = eps.names[e.world]
    rows = [episode_record(eps, e, r) for e, r in zip(episodes, records, strict=True)]
    extra = {} if seed_index is None else {"model_seed": seed_index, "models": str(models)}
    return result_row(method, cfg.worlds[ei], cfg.bins[bi], rows, spec, **extra)


def method_runs(cfg: EvalConfig) -> list[tuple[str, int | None, Path | None]]:
    """(method, training-seed index or None, model directory) for every run to evaluate."""
    runs: list[tuple[str, int | None, Path | None]] = []
    for method in cfg.methods:
        dirs = cfg.model_seeds.get(method)
        if method == "dwa":
            runs.append((method, None, None))
        elif dirs:
            runs += [(method, i, Path(d)) for i, d in enumerate(dirs)]
        else:
            runs.append((method, None, Path(cfg.models)))
    return runs


def split_warnings(eps: EpisodeSet, runs: list[tuple[str, int | None, Path | None]]) -> list[str]:
    """One line per checkpoint that trained or was selected on a world being evaluated, and
    per checkpoint that records no worlds at all (so nobody can tell)."""
    from training.nets.checkpoint import checkpoint_worlds

    evaluated = {w.name for w in eps.worlds}
    lines, seen = [], set()
    for method, _, models in runs:
        if models is None:
            continue
        for part in CHECKPOINTS[split_method(method)[0]].values():
            path = models / part
            if path in seen or not path.exists():
                continue
            seen.add(path)
            worlds = checkpoint_worlds(path)
            if worlds is None:
                lines.append(f"{path} records no training or selection worlds")
                continue
            for what in ("trained", "selected"):
                hit = sorted(evaluated & set(worlds.get(what, ())))
                if hit:
                    lines.append(f"{path} was {what} on evaluated world(s) {', '.join(hit)}")
    return lines


def evaluate(
    cfg: EvalConfig, spec: Spec = DEFAULT_SPEC, progress: bool = True
) -> tuple[dict[str, Any], dict[tuple[str, int, int], list[dict]]]:
    """(report with ``results`` and ``config``, raw env records per (run, entry, bin)).

    ``raw`` keys are ``(method, entry, bin)`` for single-seed methods and
    ``("method#seed", entry, bin)`` for the extra seeds; raw records keep the trajectories.
    """
    with threads(cfg.torch_threads):
        return _evaluate(cfg, spec, progress)


def _evaluate(
    cfg: EvalConfig, spec: Spec, progress: bool
) -> tuple[dict[str, Any], dict[tuple[str, int, int], list[dict]]]:
    worlds, eps = episode_set(cfg, spec)
    runs = method_runs(cfg)
    warnings = split_warnings(eps, runs)
    for line in warnings:
        print(f"pew-nav eval: warning: {line}", file=sys.stderr)
    total = len(runs) * sum(len(t) for t in eps.cells.values())
    bar = tqdm(total=total, desc="eval", unit="episode", disable=not progress, mininterval=2.0)
    results, raw = [], {}
    for method, seed_index, models in runs:
        env, policy = make_env(method, cfg, worlds, spec, models)
        key = method if not seed_index else f"{method}#{seed_index}"
        for ei, bi in eps.cells:
            bar.set_postfix(method=key, world=cfg.worlds[ei])
            records = run_tasks(env, policy, cell_tasks(eps, (ei, bi)), bar)
            results.append(
                cell_row(
                    cfg, eps, method, (ei, bi), records, spec, seed_index=seed_index, models=models
                )
            )
            raw[(key, ei, bi)] = records
        perception = getattr(env, "perception", None)
        if perception is not None and hasattr(perception, "renderer"):
            perception.renderer.close()
    bar.close()
    report = {"results": results, "config": report_config(cfg, spec), "warnings": warnings}
    return report, raw


def report_config(cfg: EvalConfig, spec: Spec) -> dict[str, Any]:
    """The report's ``config``: what defines the episode set and the models evaluated."""
    out = {
        "methods": list(cfg.methods),
        "worlds": list(cfg.worlds),
        "bins": [list(b) for b in cfg.bins],
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "models": cfg.models,
        "episode_time_s": cfg.episode_time_s,
        "episode_keying": "seed, world identity, bin, episode index (training.envs.episodes)",
        "spec": spec.to_dict(),
    }
    if cfg.model_seeds:
        out["model_seeds"] = {m: list(d) for m, d in cfg.model_seeds.items()}
    if cfg.no_turn_back:
        out["no_turn_back"] = True
    if cfg.visit_memory:
        out["visit_memory"] = cfg.visit_memory
    if cfg.collision_margin_m:
        out["collision_margin_m"] = cfg.collision_margin_m
    if cfg.actuation != "ideal":
        out["actuation"] = cfg.actuation
    if cfg.shield:
        out["shield"] = True
    if "dwa" in cfg.methods or cfg.shield:
        from pew_runtime.contract.dwa import DWAConfig

        out["dwa"] = DWAConfig.from_dict(cfg.dwa).to_dict()
    return out

"""``pew-nav eval --ray [ADDRESS]``: the evaluation's cells as Ray tasks, merged into the report a
local run writes.

The driver builds the episode set (``evaluate.episode_set``: episodes keyed by world identity)
and fans out one task per (method run, world entry, distance bin) cell. A task runs its cell
exactly as ``evaluate.evaluate`` does, with the same env width and the cell's episodes in the
same order, so every episode shares its vectorised env with the same other episodes as locally:
that, not just the episode keying, is what makes the records bit-identical (batched network
and lidar arithmetic can differ in the last bit with the batch it runs in, which would flip a
close outcome now and then). A cell is therefore the smallest chunk.

Each worker process builds the evaluation worlds once and each method's env and policy once,
and reuses them for every cell it gets. The driver turns the returned env records into the
report's rows with the same functions as the local run, in the local run's order, and shows
progress as episodes finish (the tasks count them on a small Ray actor).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from training.cluster.session import cluster_cpus, ray_session
from training.envs.episodes import EpisodeSet, build_episode_set
from training.evaluation.evaluate import (
    EvalConfig,
    cell_row,
    cell_tasks,
    make_env,
    method_runs,
    report_config,
    run_tasks,
    split_warnings,
)
from training.worlds.nav_worlds import NavWorld

# Per worker process: the evaluation's worlds and, per method run, its env and policy.
_WORLDS: dict[Any, list[NavWorld]] = {}
_ENVS: dict[Any, tuple[Any, Any]] = {}


class _Counter:
    """Episodes finished so far, summed over all tasks (a Ray actor)."""

    def __init__(self) -> None:
        self.n = 0

    def add(self, k: int) -> None:
        self.n += k

    def value(self) -> int:
        return self.n


class _RemoteBar:
    """What ``run_tasks`` calls ``update(1)`` on per finished episode; batched so a cell of 500
    episodes is not 500 messages."""

    def __init__(self, counter: Any, every_s: float = 1.0) -> None:
        self.counter, self.every_s = counter, every_s
        self.pending, self.last = 0, time.monotonic()

    def update(self, k: int) -> None:
        self.pending += k
        if time.monotonic() - self.last >= self.every_s:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self.counter.add.remote(self.pending)
        self.pending, self.last = 0, time.monotonic()


def run_cell(
    cfg: EvalConfig,
    eps: EpisodeSet,
    spec_dict: dict,
    method: str,
    models: str | None,
    cell: tuple[int, int],
    counter: Any = None,
    threads: int = 1,
) -> list[dict]:
    """Worker: one cell's env records, in episode order (what ``run_tasks`` returns)."""
    import torch

    # Ray starts workers with one OpenMP thread; the driver's count is what a local run uses,
    # and the batched policies' last bits depend on it (measured: 1 vs 2 threads moved path
    # lengths by up to 1e-6 m).
    torch.set_num_threads(threads)
    spec = Spec.from_dict(spec_dict)
    key = (tuple(eps.identities), repr(spec_dict))
    if key not in _WORLDS:
        _WORLDS.clear()
        _ENVS.clear()
        # The worlds travel inside the episode set (a ROS map's file need not be on a worker);
        # rasterised here once, as evaluate.episode_set does.
        _WORLDS[key] = [NavWorld(w, spec) for w in eps.worlds]
    worlds = _WORLDS[key]
    env_key = (key, method, models, cfg.n_envs, cfg.episode_time_s, repr(cfg.dwa))
    if env_key not in _ENVS:
        path = Path(models) if models is not None else None
        _ENVS[env_key] = make_env(method, cfg, worlds, spec, path)
    env, policy = _ENVS[env_key]
    bar = _RemoteBar(counter) if counter is not None else None
    records = run_tasks(env, policy, cell_tasks(eps, cell), bar)  # type: ignore[arg-type]
    if bar is not None:
        bar.flush()
    return records


def evaluate_on_ray(
    cfg: EvalConfig,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    address: str = "local",
    workers: int = 0,
    threads: int | None = None,
) -> tuple[dict[str, Any], dict[tuple[str, int, int], list[dict]]]:
    """What ``evaluate.evaluate(cfg, spec)`` returns, computed on a Ray cluster; at most
    ``workers`` cells at a time (0: one per cluster CPU), each task's torch with ``threads``
    threads (None: ``cfg.torch_threads``, what a local run uses, so the records match)."""
    if threads is None:
        threads = cfg.torch_threads
    # The same episode set as evaluate.episode_set's, without rasterising the worlds here:
    # the driver only needs the episodes (tens of seconds to draw at 100 per cell, so it is
    # drawn once, here, and shipped; the workers drive the worlds).
    eps = build_episode_set(cfg.worlds, cfg.bins, cfg.episodes, cfg.seed, spec)
    runs = method_runs(cfg)
    warnings = split_warnings(eps, runs)
    for line in warnings:
        print(f"pew-nav eval: warning: {line}", file=sys.stderr)
    jobs = [
        (method, seed_index, models, cell)
        for method, seed_index, models in runs
        for cell in eps.cells
    ]
    total = sum(len(eps.cells[cell]) for *_, cell in jobs)
    bar = tqdm(total=total, desc="eval (ray)", unit="episode", disable=not progress)
    records: dict[int, list[dict]] = {}
    with ray_session(address) as ray:
        counter = ray.remote(num_cpus=0)(_Counter).remote()
        task = ray.remote(num_cpus=1, max_retries=1)(run_cell)
        limit = workers if workers > 0 else cluster_cpus(ray)
        cfg_ref, eps_ref, spec_dict = ray.put(cfg), ray.put(eps), spec.to_dict()
        pending, in_flight = list(enumerate(jobs)), {}
        while pending or in_flight:
            while pending and len(in_flight) < limit:
                k, (method, _, models, cell) = pending.pop(0)
                path = None if models is None else str(models)
                ref = task.remote(cfg_ref, eps_ref, spec_dict, method, path, cell, counter, threads)
                in_flight[ref] = k
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
            for ref in ready:
                records[in_flight.pop(ref)] = ray.get(ref)
            bar.n = min(total, ray.get(counter.value.remote()))
            bar.refresh()
        ray.kill(counter)
    bar.n = total
    bar.close()
    # The rows, in the local run's order and built by the same functions as there.
    results, raw = [], {}
    for k, (method, seed_index, models, (ei, bi)) in enumerate(jobs):
        key = method if not seed_index else f"{method}#{seed_index}"
        row = cell_row(
            cfg, eps, method, (ei, bi), records[k], spec, seed_index=seed_index, models=models
        )
        results.append(row)
        raw[(key, ei, bi)] = records[k]
    report = {"results": results, "config": report_config(cfg, spec), "warnings": warnings}
    return report, raw

"""HL training-env throughput (decisions/s), the old path and the new one side by side.

* old: ten fixed worlds, the LL run by torch eager (one torch thread, as the trainer pinned it),
  numpy's BLAS left at its default threads -- the env as the shipped HLs trained in it;
* new: a stream of fresh homes (one per slot, ``training.world_stream``), the LL in numpy
  (``training.fast_policy``), torch and BLAS pinned to one thread (``training.threads``).

Both envs take the same random actions; rounds alternate old/new so load drifts hit both.
Prints the median time of one 16-row LL forward three ways, then per method the median
decisions/s of each path, their ratio and the new path's world count. Random actions are not
a trained policy's (more collisions end episodes early), so absolute figures are for
comparison only.

Run: ``python benchmarks/bench_hl_env.py [--methods hl-lidar,hl-oracle,pew-hrl] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from training.checkpoint import load_checkpoint
from training.fast_policy import NumpyMLP
from training.methods import build_hl_env
from training.threads import threads


def torch_actor(path: Path):
    """The LL as the old env ran it: torch eager, one call per tick."""
    actor, _, _ = load_checkpoint(path)

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        return actor(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).numpy()

    return act


def rate(env, rng: np.random.Generator, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.integers(0, env.n_actions, env.cfg.n_envs))
    return steps * env.cfg.n_envs / (time.perf_counter() - t0)


def ll_call_ms(ll: Path, rounds: int) -> dict[str, float]:
    """Median ms of one 16-row LL forward: torch (1 thread), numpy with OpenBLAS's default
    threads, numpy pinned to one thread (what the trainers do since training.threads)."""
    actor, _, _ = load_checkpoint(ll)
    fast = NumpyMLP(actor)
    obs = np.random.default_rng(0).uniform(0, 2, (16, len(actor.norm.scale))).astype(np.float32)
    torch.set_num_threads(1)

    def timed(fn) -> float:
        t0 = time.perf_counter()
        for _ in range(200):
            fn()
        return (time.perf_counter() - t0) / 200 * 1e3

    out: dict[str, list[float]] = {
        "torch, 1 thread": [],
        "numpy, BLAS default": [],
        "numpy, BLAS 1": [],
    }
    for _ in range(rounds):
        with torch.no_grad():
            out["torch, 1 thread"].append(timed(lambda: actor(torch.from_numpy(obs))))
        with threadpool_limits(limits=os.cpu_count()):
            out["numpy, BLAS default"].append(timed(lambda: fast(obs)))
        with threadpool_limits(limits=1):
            out["numpy, BLAS 1"].append(timed(lambda: fast(obs)))
    return {k: statistics.median(v) for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", default="hl-lidar,hl-oracle,pew-hrl")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=8, help="env steps (16 decisions each) per round")
    p.add_argument("--models", type=Path, default=Path("models"))
    args = p.parse_args(argv)
    ll, pew = args.models / "ll.pt", args.models / "pew_lite.onnx"
    print(f"cpu: {os.cpu_count()} logical cores; rounds {args.rounds} x {args.steps} steps")
    calls = ll_call_ms(ll, args.rounds)
    print("LL forward, 16 rows: " + ", ".join(f"{k} {v:.2f} ms" for k, v in calls.items()))
    for method in args.methods.split(","):
        old = build_hl_env(method, "fixed10", ll, pew, seed=0)
        old.ll_policy = torch_actor(ll)
        new = build_hl_env(method, "default", ll, pew, seed=0)
        rng_old, rng_new = np.random.default_rng(1), np.random.default_rng(1)
        old.reset(seed=0)
        new.reset(seed=0)
        figures: dict[str, list[float]] = {"old": [], "new": []}
        torch.set_num_threads(1)
        for _ in range(args.rounds):
            with threadpool_limits(limits=os.cpu_count()):
                figures["old"].append(rate(old, rng_old, args.steps))
            with threads(1):
                figures["new"].append(rate(new, rng_new, args.steps))
        mo, mn = statistics.median(figures["old"]), statistics.median(figures["new"])
        print(
            f"{method:10s} old {mo:6.1f} decisions/s  new {mn:6.1f} decisions/s  "
            f"ratio {mn / mo:4.2f}x  (new path ran in {len(new.worlds_seen)} homes)"
        )
        old.close()
        new.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""HL training-env throughput (decisions/s), the old path and the new one side by side.

* old: ten fixed worlds, the LL run by torch eager (one torch thread, as the trainer pinned it),
  numpy's BLAS left at its default threads, the camera rendered by pybullet's TinyRenderer --
  the env as the first shipped HLs trained in it;
* new: a stream of fresh homes (one per slot, ``training.world_stream``), the LL in numpy
  (``training.fast_policy``), torch and BLAS pinned to one thread (``training.threads``), the
  camera ray-cast (``sim_bridge.raycast_camera``, the same pixels);
* for methods with a camera, also the new path with pybullet's camera, which isolates what
  the ray-cast camera alone gives;
* with ``--new-pew FILE``, also the new path with that PEW model (e.g. the ``micro`` variant's
  export), which isolates what a cheaper network gives;
* with ``--profile``, where the new paths' time goes (cProfile): the lidar cast, the LL
  forward, PEW inference, rendering and everything else, and how many robots move per LL tick
  on average (the lockstep: a robot whose subgoal ended waits for the others).

All envs take the same random actions; rounds alternate between them so load drifts hit all.
Prints the median time of one 16-row LL forward three ways, then per method the median
decisions/s of each path, the ratios and the new path's world count. Random actions are not
a trained policy's (more collisions end episodes early), so absolute figures are for
comparison only.

Run: ``python benchmarks/bench_hl_env.py [--methods hl-lidar,hl-oracle,pew-hrl] [--rounds 5]
[--new-pew runs/pew_micro/pew.onnx] [--profile]``
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from training.checkpoint import load_checkpoint
from training.fast_policy import NumpyMLP
from training.methods import HL_METHODS, build_hl_env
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


# Where a new-path step's time goes: (file suffix, function name) as cProfile reports them;
# onnxruntime's session run is a built-in, reported under file "~".
PROFILE_PARTS = {
    "lidar cast": ("multi_grid.py", "_cast_multi"),
    "LL forward": ("fast_policy.py", "__call__"),
    "PEW inference": ("~", "<built-in method onnxruntime.capi.onnxruntime_pybind11_state.run>"),
    "rendering": ("raycast_camera.py", "_render"),
}


def profile_line(env, rng: np.random.Generator, steps: int) -> str:
    """Shares of one run of ``steps`` env steps, and the mean robots moving per LL tick."""
    moving: list[int] = []
    cast = env.grids.cast

    def counted(world_idx, poses):
        moving.append(len(poses))
        return cast(world_idx, poses)

    env.grids.cast = counted
    prof = cProfile.Profile()
    with threads(1):
        prof.enable()
        rate(env, rng, steps)
        prof.disable()
    env.grids.cast = cast
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    total = sum(v[2] for v in stats.values())
    parts = {}
    for part, (file, name) in PROFILE_PARTS.items():
        parts[part] = sum(v[2] for (f, _, n), v in stats.items() if f.endswith(file) and n == name)
    parts["everything else"] = total - sum(parts.values())
    shares = ", ".join(f"{k} {v / total:4.0%}" for k, v in parts.items())
    per_tick = statistics.fmean(moving) if moving else 0.0
    return f"{shares}; {per_tick:.1f} of {env.cfg.n_envs} robots move per LL tick"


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
    p.add_argument(
        "--new-pew",
        type=Path,
        help="also run the new path with this PEW model (.onnx or .pt) for methods with PEW",
    )
    p.add_argument(
        "--profile", action="store_true", help="also print where the new paths' time goes"
    )
    args = p.parse_args(argv)
    ll, pew = args.models / "ll.pt", args.models / "pew_lite.onnx"
    if args.new_pew is not None and not args.new_pew.is_file():
        p.error(f"--new-pew: no such file {args.new_pew}")
    print(f"cpu: {os.cpu_count()} logical cores; rounds {args.rounds} x {args.steps} steps")
    calls = ll_call_ms(ll, args.rounds)
    print("LL forward, 16 rows: " + ", ".join(f"{k} {v:.2f} ms" for k, v in calls.items()))
    for method in args.methods.split(","):
        envs = {
            "old": build_hl_env(method, "fixed10", ll, pew, seed=0, camera="pybullet"),
            "new": build_hl_env(method, "default", ll, pew, seed=0, camera="raycast"),
        }
        envs["old"].ll_policy = torch_actor(ll)
        if hasattr(envs["new"].perception, "renderer"):
            envs["new, pybullet camera"] = build_hl_env(
                method, "default", ll, pew, seed=0, camera="pybullet"
            )
        uses_pew = HL_METHODS[method][1] == "pew"
        if args.new_pew is not None and uses_pew:
            envs["new, --new-pew"] = build_hl_env(
                method, "default", ll, args.new_pew, seed=0, camera="raycast"
            )
        rngs = {name: np.random.default_rng(1) for name in envs}
        for env in envs.values():
            env.reset(seed=0)
        figures: dict[str, list[float]] = {name: [] for name in envs}
        torch.set_num_threads(1)
        for _ in range(args.rounds):
            for name, env in envs.items():
                if name == "old":
                    with threadpool_limits(limits=os.cpu_count()):
                        figures[name].append(rate(env, rngs[name], args.steps))
                else:
                    with threads(1):
                        figures[name].append(rate(env, rngs[name], args.steps))
        med = {name: statistics.median(v) for name, v in figures.items()}
        line = f"{method:10s} old {med['old']:6.1f} decisions/s  new {med['new']:6.1f}  "
        line += f"ratio {med['new'] / med['old']:4.2f}x"
        if "new, pybullet camera" in med:
            cam = med["new, pybullet camera"]
            line += f"  (new, pybullet's camera {cam:6.1f}: the camera {med['new'] / cam:4.2f}x)"
        if "new, --new-pew" in med:
            alt = med["new, --new-pew"]
            line += f"  (new with {args.new_pew.name}: {alt:6.1f}, {alt / med['old']:4.2f}x old)"
        print(line + f"  (new path ran in {len(envs['new'].worlds_seen)} homes)")
        if args.profile:
            for name in [n for n in envs if n in ("new", "new, --new-pew")]:
                print(f"  profile, {name}: {profile_line(envs[name], rngs[name], args.steps)}")
        for env in envs.values():
            env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""HL training-env throughput (decisions/s): an old revision and this tree, side by side.

* old: the project as it was before the HL env's speed work (``--old-rev``, by default
  8caf233, the last commit before it), run from a copy of that revision in a child process:
  ten fixed worlds, the LL in torch eager, the camera rendered by pybullet's TinyRenderer, the
  grid lidar marching cells, a Python loop over the control ticks -- the env the first shipped
  HLs trained in, with numpy's BLAS at its default threads and torch at one, as they ran;
* new: a stream of fresh homes (one per slot, ``training.worlds.stream``), the LL and every
  control tick of a decision in one compiled call (``training.envs.hl_rollout``), the lidar by cell
  faces (``sim_bridge.grid.edge_cast``), the camera ray-cast (``sim_bridge.grid.raycast_camera``,
  the same pixels), torch and BLAS pinned to one thread (``training.threads``), as training
  builds it;
* new, Python loop: the same with the numpy LL and the env's tick-by-tick Python loop (as
  evaluation runs it), which isolates what the compiled loop gives;
* for methods with a camera, also the new path with pybullet's camera, which isolates the
  ray-cast camera;
* with ``--new-pew FILE``, also the new path with that PEW model (e.g. the ``micro``
  variant's export), which isolates what a cheaper network gives;
* with ``--profile``, where the new paths' time goes (cProfile): the compiled subgoal loop
  (or, in the Python loop, the lidar cast and the LL forward), PEW inference, rendering and
  everything else, and how many robots move per LL tick on average (the lockstep: a robot
  whose subgoal ended waits for the others).

Every env takes the same random actions; rounds alternate between them so load drifts hit
all. Prints the median time of one 16-row LL forward four ways, then per method the median
decisions/s of each path and the ratios to the old one. Random actions are not a trained
policy's (more collisions end episodes early), so absolute figures are for comparison only.

Run: ``python benchmarks/bench_hl_env.py [--methods hl-lidar,pew-hrl] [--rounds 5]
[--old-rev 8caf233 | --old-tree DIR] [--new-pew runs/pew_micro/pew.onnx] [--profile]``
(``--old-rev`` needs a git checkout; ``--old-tree`` takes a copy of the old code instead).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from training.methods import HL_METHODS, build_hl_env
from training.nets.checkpoint import load_checkpoint
from training.nets.fast_policy import CompiledMLP, NumpyMLP
from training.threads import threads

REPO = Path(__file__).resolve().parents[1]
# The last commit before the HL env's speed work (world stream, numpy LL, ray-cast camera).
OLD_REV = "8caf233"
# What the old code's HL env knew; other methods print no old figure.
OLD_METHODS = ("pew-hrl", "hl-lidar", "hl-lidar-rgb")

# Runs in a child process with the old revision first on sys.path: builds its env, says
# "ready", then times one round of env steps per line it reads and prints decisions/s.
OLD_DRIVER = """
import sys, time
from pathlib import Path
import numpy as np, torch
from training.methods import build_hl_env
method, ll, pew, steps = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4])
env = build_hl_env(method, "default", ll, pew, seed=0)
torch.set_num_threads(1)
rng = np.random.default_rng(1)
env.reset(seed=0)
print("ready", flush=True)
for _ in sys.stdin:
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.integers(0, env.n_actions, env.cfg.n_envs))
    print(steps * env.cfg.n_envs / (time.perf_counter() - t0), flush=True)
"""


def old_tree(rev: str, into: Path) -> Path:
    """A copy of revision ``rev`` of this repository under ``into`` (git archive)."""
    target = into / rev
    if (target / "training").is_dir():
        return target
    target.mkdir(parents=True, exist_ok=True)
    tar = into / f"{rev}.tar"
    try:
        subprocess.run(
            ["git", "-C", str(REPO), "archive", "--format=tar", "-o", str(tar), rev],
            check=True,
            capture_output=True,
            text=True,
        )
    except (OSError, subprocess.CalledProcessError) as e:
        detail = getattr(e, "stderr", "") or str(e)
        raise SystemExit(
            f"--old-rev {rev}: cannot read it from {REPO} with git ({detail.strip()}); "
            "pass --old-tree DIR with a copy of the old code instead"
        ) from None
    with tarfile.open(tar) as archive:
        # The "data" filter (refuse links out of the tree) exists from Python 3.11.4 on.
        safe = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
        archive.extractall(target, **safe)
    tar.unlink()
    return target


class OldEnv:
    """The old revision's HL env in a child process, timed a round at a time."""

    def __init__(self, tree: Path, method: str, ll: Path, pew: Path, steps: int) -> None:
        env = {**os.environ, "PYTHONPATH": str(tree)}
        args = [sys.executable, "-c", OLD_DRIVER, method, str(ll.resolve()), str(pew.resolve())]
        self.proc = subprocess.Popen(
            [*args, str(steps)],
            cwd=tree,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            raise SystemExit(f"the old env ({tree}) did not start:\n{self.proc.stderr.read()}")

    def round(self) -> float:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def rate(env, rng: np.random.Generator, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.integers(0, env.n_actions, env.cfg.n_envs))
    return steps * env.cfg.n_envs / (time.perf_counter() - t0)


# Where a new-path step's time goes: (file suffix, function name) as cProfile reports them;
# onnxruntime's session run is a built-in, reported under file "~".
PROFILE_PARTS = {
    "subgoal loop (compiled)": ("hl_rollout.py", "run_subgoals"),
    "lidar cast": ("multi_grid.py", "cast_multi"),
    "LL forward": ("fast_policy.py", "__call__"),
    "PEW inference": ("~", "<built-in method onnxruntime.capi.onnxruntime_pybind11_state.run>"),
    "rendering": ("raycast_camera.py", "_render"),
}


def profile_line(env, rng: np.random.Generator, steps: int) -> str:
    """Shares of one run of ``steps`` env steps, and (for the Python loop, which casts once
    per tick) the mean robots moving per LL tick."""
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
    parts = {k: v for k, v in parts.items() if v > 0}
    parts["everything else"] = total - sum(parts.values())
    shares = ", ".join(f"{k} {v / total:4.0%}" for k, v in parts.items())
    if not moving:
        return shares
    per_tick = statistics.fmean(moving)
    return f"{shares}; {per_tick:.1f} of {env.cfg.n_envs} robots move per LL tick"


def ll_call_ms(ll: Path, rounds: int) -> dict[str, float]:
    """Median ms of one 16-row LL forward: torch (1 thread), numpy with OpenBLAS's default
    threads, numpy pinned to one thread, and the compiled MLP (training.nets.fast_policy)."""
    actor, _, _ = load_checkpoint(ll)
    fast, compiled = NumpyMLP(actor), CompiledMLP(actor)
    obs = np.random.default_rng(0).uniform(0, 2, (16, len(actor.norm.scale))).astype(np.float32)
    compiled(obs)  # compile outside the timing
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
        "compiled": [],
    }
    for _ in range(rounds):
        with torch.no_grad():
            out["torch, 1 thread"].append(timed(lambda: actor(torch.from_numpy(obs))))
        with threadpool_limits(limits=os.cpu_count()):
            out["numpy, BLAS default"].append(timed(lambda: fast(obs)))
        with threadpool_limits(limits=1):
            out["numpy, BLAS 1"].append(timed(lambda: fast(obs)))
            out["compiled"].append(timed(lambda: compiled(obs)))
    return {k: statistics.median(v) for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", default="hl-lidar,pew-hrl")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=8, help="env steps (16 decisions each) per round")
    p.add_argument("--models", type=Path, default=Path("models"))
    p.add_argument("--old-rev", default=OLD_REV, help="the old code's git revision")
    p.add_argument("--old-tree", type=Path, help="a copy of the old code (instead of --old-rev)")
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
    for path in (ll, pew):
        if not path.is_file():
            p.error(f"--models: no {path.name} in {args.models}")
    if args.new_pew is not None and not args.new_pew.is_file():
        p.error(f"--new-pew: no such file {args.new_pew}")
    if args.old_tree is not None and not (args.old_tree / "training").is_dir():
        p.error(f"--old-tree: {args.old_tree} holds no copy of the project (no training/)")
    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in HL_METHODS]
    if unknown:
        p.error(f"--methods: unknown {', '.join(unknown)} (choose from {', '.join(HL_METHODS)})")
    with tempfile.TemporaryDirectory(prefix="pew-bench-old-") as tmp:
        tree = args.old_tree or old_tree(args.old_rev, Path(tmp))
        print(f"cpu: {os.cpu_count()} logical cores; rounds {args.rounds} x {args.steps} steps")
        print(f"old: {args.old_tree or 'revision ' + args.old_rev}")
        calls = ll_call_ms(ll, args.rounds)
        print("LL forward, 16 rows: " + ", ".join(f"{k} {v:.2f} ms" for k, v in calls.items()))
        for method in methods:
            run_method(method, tree, ll, pew, args)
    return 0


def run_method(method: str, tree: Path, ll: Path, pew: Path, args: argparse.Namespace) -> None:
    envs = {
        "new": build_hl_env(method, "default", ll, pew, seed=0, camera="raycast"),
        "new, Python loop": build_hl_env(
            method, "default", ll, pew, seed=0, camera="raycast", compiled=False
        ),
    }
    if hasattr(envs["new"].perception, "renderer"):
        envs["new, pybullet camera"] = build_hl_env(
            method, "default", ll, pew, seed=0, camera="pybullet"
        )
    if args.new_pew is not None and HL_METHODS[method][1] == "pew":
        envs["new, --new-pew"] = build_hl_env(
            method, "default", ll, args.new_pew, seed=0, camera="raycast"
        )
    rngs = {name: np.random.default_rng(1) for name in envs}
    for env in envs.values():
        env.reset(seed=0)
    old = OldEnv(tree, method, ll, pew, args.steps) if method in OLD_METHODS else None
    figures: dict[str, list[float]] = {name: [] for name in ["old", *envs]}
    torch.set_num_threads(1)
    with threads(1):
        for name, env in envs.items():  # compile and warm up outside the timing
            rate(env, rngs[name], 1)
    for _ in range(args.rounds):
        if old is not None:
            figures["old"].append(old.round())
        for name, env in envs.items():
            with threads(1):
                figures[name].append(rate(env, rngs[name], args.steps))
    if old is not None:
        old.close()
    med = {name: statistics.median(v) for name, v in figures.items() if v}
    base = med.get("old")
    line = f"{method:10s} old {base:6.1f} decisions/s" if base else f"{method:10s} old   n/a"
    for name in envs:
        ratio = f" ({med[name] / base:4.2f}x old)" if base else ""
        line += f"  {name} {med[name]:6.1f}{ratio}"
    print(line + f"  (new path ran in {len(envs['new'].worlds_seen)} homes)")
    if args.profile:
        for name in [n for n in envs if n in ("new", "new, Python loop", "new, --new-pew")]:
            print(f"  profile, {name}: {profile_line(envs[name], rngs[name], args.steps)}")
    for env in envs.values():
        env.close()


if __name__ == "__main__":
    raise SystemExit(main())

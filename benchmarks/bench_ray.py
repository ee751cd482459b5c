"""Ray scaling on this machine's local cluster (127.0.0.1): experience collection, evaluation and
PEW data, each in-process and with 1 and 2 Ray workers (docs/results.md, "Ray", records its
output).

    python benchmarks/bench_ray.py [--what collect,collect-hl,eval,data] [--ll-steps 12000]

* collect: the LL trainer (DDPG with TD3's critics, 256 wide, 16 envs per actor, 0.25 updates
  per env step, as the "default" preset) for ``--ll-steps`` env steps from a fresh run: learner
  updates/s and env steps/s over the whole run, and the learner's busy/waiting shares;
* collect-hl: the HL trainer (hl-lidar: the DQN of the "default" preset over the shipped LL,
  16 envs per actor) for ``--hl-decisions`` decisions: decisions/s and updates/s;
* eval: ``pew-nav eval`` of hl-lidar (shipped models) on test-a and test-b, two bins,
  ``--episodes`` each, at torch's default thread count and at one: episodes/s (all warmed up);
* data: PEW data (2 train worlds + 1 held-out, ``--samples``): samples/s.

Every Ray figure is from one cluster started here (``training.cluster.session.start_local``); its
start time is printed separately. Prints the load average before each part: figures from a machine
whose cores other jobs hold are not comparable to a quiet one's.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time

import torch

DEFAULT_THREADS = torch.get_num_threads()


def load() -> str:
    return f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"


def collect(steps: int, workers_list: list[int]) -> None:
    from pew_runtime.contract.spec import DEFAULT_SPEC as spec
    from training.cluster.collect import CollectConfig, CollectStats, train_on_ray
    from training.envs.ll import LLEnvConfig, LLVecEnv
    from training.nets.policy import ll_obs_scale
    from training.rl.ddpg import DDPGConfig, DDPGLearner
    from training.rl.ddpg import train as train_ddpg

    def cfg(out: str) -> DDPGConfig:
        return DDPGConfig(
            out=out,
            total_steps=steps,
            hidden=256,
            twin_critics=True,
            target_noise=0.2,
            learning_starts=2000,
            save_every=10**9,
        )

    env_cfg = LLEnvConfig(n_envs=16)
    with tempfile.TemporaryDirectory() as tmp:
        print(f"collect, {load()}")
        c = cfg(f"{tmp}/local")
        env = LLVecEnv(env_cfg, spec, seed=0)
        t0 = time.perf_counter()
        train_ddpg(c, env, spec, ll_obs_scale(spec), progress=False)
        dt = time.perf_counter() - t0
        updates = int(steps * c.updates_per_env_step)
        print(
            f"  in-process trainer: {steps / dt:7.1f} env steps/s, {updates / dt:6.1f} updates/s "
            f"({dt:.1f} s)"
        )
        for n in workers_list:
            c = cfg(f"{tmp}/ray{n}")
            stats = CollectStats()
            train_on_ray(
                "ddpg",
                functools.partial(LLVecEnv, env_cfg, spec),
                lambda info, c=c: DDPGLearner(c, spec, ll_obs_scale(spec), info["obs_dim"]),
                CollectConfig(workers=n, sync_every=50),
                progress=False,
                stats=stats,
            )
            s = stats.summary()
            print(
                f"  ray, {n} worker(s):  {s['env_steps_per_s']:7.1f} env steps/s, "
                f"{s['updates_per_s']:6.1f} updates/s ({s['wall_s']:.1f} s; learner busy "
                f"{s['learner_busy']:.0%}, waiting {s['learner_waiting']:.0%}; "
                f"{s['rounds']} rounds, {s['weight_syncs']} weight hand-outs)"
            )


def collect_hl(decisions: int, workers_list: list[int]) -> None:
    """The HL trainer (hl-lidar, "default" preset's DQN and 16 envs per actor, the shipped LL),
    for ``decisions`` decisions, learning from decision 200."""
    from pathlib import Path

    from pew_runtime.contract.spec import DEFAULT_SPEC as spec
    from training.cluster.collect import CollectConfig, CollectStats, train_on_ray
    from training.methods import build_hl_env
    from training.nets.policy import hl_obs_scale
    from training.rl.dqn import DQNConfig, DQNLearner
    from training.rl.dqn import train as train_dqn

    ll = Path(__file__).resolve().parents[1] / "models" / "ll.pt"
    factory = functools.partial(build_hl_env, "hl-lidar", "default", ll, None, spec=spec)
    scale, n_actions = hl_obs_scale(spec, 0), spec.subgoals.n_actions

    def cfg(out: str) -> DQNConfig:
        return DQNConfig(out=out, role="hl-lidar", total_steps=decisions, learning_starts=200)

    with tempfile.TemporaryDirectory() as tmp:
        print(f"collect-hl, {load()}")
        c, env = cfg(f"{tmp}/local"), factory(seed=0)
        t0 = time.perf_counter()
        train_dqn(c, env, spec, scale, n_actions, progress=False)
        dt = time.perf_counter() - t0
        updates = int(decisions * c.updates_per_env_step)
        print(
            f"  in-process trainer: {decisions / dt:6.1f} decisions/s, {updates / dt:6.1f} "
            f"updates/s ({dt:.1f} s)"
        )
        for n in workers_list:
            c = cfg(f"{tmp}/ray{n}")
            stats = CollectStats()
            train_on_ray(
                "dqn",
                factory,
                lambda info, c=c: DQNLearner(c, spec, scale, n_actions),
                CollectConfig(workers=n, sync_every=50),
                progress=False,
                stats=stats,
            )
            s = stats.summary()
            print(
                f"  ray, {n} worker(s):  {s['env_steps_per_s']:6.1f} decisions/s, "
                f"{s['updates_per_s']:6.1f} updates/s ({s['wall_s']:.1f} s; learner busy "
                f"{s['learner_busy']:.0%}, waiting {s['learner_waiting']:.0%})"
            )


def evaluate(episodes: int, workers_list: list[int]) -> None:
    """In-process and on Ray, at torch's default thread count and at one thread: a local eval
    uses the default, and the Ray tasks match the driver's count (ray_eval)."""
    from training.cluster.eval import evaluate_on_ray
    from training.evaluation.evaluate import EvalConfig
    from training.evaluation.evaluate import evaluate as evaluate_local

    cfg = EvalConfig(
        methods=("hl-lidar",),
        worlds=("test-a", "test-b"),
        bins=((2.0, 5.0), (5.0, 8.0)),
        episodes=episodes,
    )
    total = 4 * episodes
    # Warm the workers up first (process start, imports, worlds): a long evaluation pays that
    # once, so it is left out of every figure below; the in-process run is warmed the same way.
    warm = EvalConfig(methods=cfg.methods, worlds=cfg.worlds, bins=cfg.bins, episodes=1)
    evaluate_on_ray(warm, progress=False, workers=max(workers_list))
    evaluate_local(warm, progress=False)
    for threads in sorted({DEFAULT_THREADS, 1}, reverse=True):
        torch.set_num_threads(threads)
        print(f"eval, torch threads {threads}, {load()}")
        t0 = time.perf_counter()
        local, _ = evaluate_local(cfg, progress=False)
        dt = time.perf_counter() - t0
        print(f"  in-process: {total / dt:5.2f} episodes/s ({total} episodes, {dt:.1f} s)")
        for n in workers_list:
            t0 = time.perf_counter()
            report, _ = evaluate_on_ray(cfg, progress=False, workers=n)
            dt = time.perf_counter() - t0
            same = json.dumps(report, sort_keys=True) == json.dumps(local, sort_keys=True)
            print(
                f"  ray, {n} worker(s): {total / dt:5.2f} episodes/s ({dt:.1f} s), "
                f"report {'identical to' if same else 'DIFFERENT from'} the in-process one"
            )
    torch.set_num_threads(DEFAULT_THREADS)


def data(samples: int, workers_list: list[int]) -> None:
    from training.cluster.pew_data import make_shards
    from training.pew.data import PewDataConfig, generate

    print(f"data, {load()}")
    total = samples + 40

    def cfg(out: str) -> PewDataConfig:
        return PewDataConfig(
            out=out, samples=samples, worlds=2, val_samples=40, val_worlds=1, shard_size=100
        )

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate(cfg(f"{tmp}/local"), progress=False)
        dt = time.perf_counter() - t0
        print(f"  in-process, 1 process: {total / dt:6.1f} samples/s ({dt:.1f} s)")
        for n in workers_list:
            t0 = time.perf_counter()
            ray = functools.partial(make_shards, address="local", workers=n)
            generate(cfg(f"{tmp}/ray{n}"), progress=False, make_shards=ray)
            dt = time.perf_counter() - t0
            print(f"  ray, {n} worker(s): {total / dt:6.1f} samples/s ({dt:.1f} s)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--what", default="collect,collect-hl,eval,data")
    ap.add_argument("--workers", default="1,2", help="Ray worker counts to measure")
    ap.add_argument("--ll-steps", type=int, default=12000)
    ap.add_argument("--hl-decisions", type=int, default=960)
    ap.add_argument("--episodes", type=int, default=8, help="per cell (4 cells)")
    ap.add_argument("--samples", type=int, default=400)
    args = ap.parse_args()
    workers = [int(w) for w in args.workers.split(",")]
    from training.cluster import session as cluster

    print(load())
    t0 = time.perf_counter()
    cluster.start_local(num_cpus=max(2, *workers))
    print(f"local Ray cluster started in {time.perf_counter() - t0:.1f} s")
    what = args.what.split(",")
    if "collect" in what:
        collect(args.ll_steps, workers)
    if "collect-hl" in what:
        collect_hl(args.hl_decisions, workers)
    if "eval" in what:
        evaluate(args.episodes, workers)
    if "data" in what:
        data(args.samples, workers)
    import ray

    ray.shutdown()


if __name__ == "__main__":
    main()

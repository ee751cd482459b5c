"""Experience collection on Ray rollout actors for the RL trainers: ``--ray ADDRESS --workers N``.

Ape-X's split (Horgan et al. 2018), with one learner: N rollout actors, each with its own
vectorised env (its own worlds and episode stream) and a copy of the policy network, step their
envs with exploration and send the transitions back; this process keeps the replay buffer and
the optimiser (``DQNLearner``/``DDPGLearner``, the same objects the local trainer drives), so the
checkpoint, its resuming and everything downstream are unchanged.

Collection runs in rounds, so a run is reproducible for a fixed N and seed:

* round r: every actor makes ``round_steps`` vector steps with the weights it was handed, and
  the learner adds the N batches to the buffer in actor order (never in arrival order), then
  makes the updates owed (``updates_per_env_step`` per transition, as locally);
* the learner hands out new weights once it has made ``sync_every`` (K) updates since the last
  hand-out, checked after each round; an actor pulls them at the start of its next round;
* round r+1 is queued before round r's transitions are learned from, so the actors collect while
  the learner updates: the weights that collect round r+1 are those from after round r-1.

Every input of a round (weights, global step, actor seeds) is thus fixed by N, the seed and the
config, never by timing. What still differs: a run with N actors differs from one with another N
and from the local trainer (other episode streams, the lag of a round); and bit-equality assumes
every actor's CPU computes the policy network the same way (a mixed cluster's float kernels may
not), as for any torch run on two machines.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from training.cluster.session import ClusterError, cluster_cpus, ray_session
from training.nets.checkpoint import reward_of, same_reward, trained_on
from training.nets.policy import Actor, QNet
from training.rl.ddpg import DDPGConfig, DDPGLearner, explore_actions
from training.rl.dqn import DQNConfig, DQNLearner, epsilon
from training.rl.replay import log_finished_episodes, next_obs_for_replay

EnvFactory = Callable[..., Any]  # (seed=int) -> a vectorised env (the trainers' contract)


@dataclass
class CollectConfig:
    address: str = "local"
    workers: int = 2
    sync_every: int = 50  # K: learner updates between weight hand-outs
    round_steps: int = 0  # vector steps per actor per round; 0: sized so a round owes ~K updates


class _Episodes:
    """Stands in for EpisodeLog on an actor: the finished episodes go back with the batch."""

    def __init__(self) -> None:
        self.items: list[tuple[int, float, str]] = []

    def add(self, step: int, ret: float, outcome: str) -> None:
        self.items.append((step, ret, outcome))


class RolloutWorker:
    """One rollout actor: its own env and rng; the network comes from the learner's weights."""

    def __init__(self, env_factory: EnvFactory, index: int) -> None:
        torch.set_num_threads(1)  # the actor's core is its own; more threads only contend
        self.env = env_factory(seed=index)  # reseeded by setup(): this seed is only a start
        self.index = index
        self.net: torch.nn.Module | None = None

    def describe(self) -> dict[str, Any]:
        perception = getattr(self.env, "perception", None)
        return {
            "worlds": trained_on(self.env),
            "reward": reward_of(self.env),
            "obs_dim": int(self.env.obs_dim),
            "n_actions": int(getattr(self.env, "n_actions", 0)),
            "perception_dim": int(getattr(perception, "dim", 0)),
        }

    def setup(
        self, algo: str, cfg: Any, net: torch.nn.Module, n_actions: int, start_step: int
    ) -> int:
        """Take the config and a network of the learner's shape; seed by (seed, actor, step the
        run starts from: a resumed run sees new episodes); reset the env; returns its slots."""
        self.algo, self.cfg, self.net, self.n_actions = algo, cfg, net, n_actions
        self.rng = np.random.default_rng([cfg.seed, self.index, start_step])
        self.obs = self.env.reset(seed=int(self.rng.integers(2**31)))
        self.ep_return = np.zeros(len(self.obs))
        return len(self.obs)

    def collect(
        self, weights: dict[str, torch.Tensor], base_step: int, n_steps: int, stride: int
    ) -> dict[str, Any]:
        """``n_steps`` vector steps; step k counts as global step ``base_step + k * stride``
        (for the exploration schedule and the episode log)."""
        assert self.net is not None, "setup() first"
        self.net.load_state_dict(weights)
        cfg, rng, n_envs = self.cfg, self.rng, len(self.obs)
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("obs", "actions", "rewards", "next_obs", "discount")
        }
        episodes = _Episodes()
        t0 = time.perf_counter()
        for k in range(n_steps):
            step = base_step + k * stride
            obs = self.obs
            if self.algo == "dqn":
                with torch.no_grad():
                    greedy = self.net(torch.from_numpy(obs)).argmax(dim=1).numpy()
                explore = rng.random(n_envs) < epsilon(cfg, step)
                actions = np.where(explore, rng.integers(0, self.n_actions, n_envs), greedy)
            else:
                actions = explore_actions(cfg, self.net, obs, step, rng)
            next_obs, reward, term, trunc, info = self.env.step(actions)
            k_steps = info.get("discount_steps", np.ones(n_envs))
            discount = (cfg.gamma**k_steps) * (1.0 - term.astype(np.float32))
            for key, value in (
                ("obs", obs),
                ("actions", actions),
                ("rewards", reward),
                ("next_obs", next_obs_for_replay(next_obs, info)),
                ("discount", discount.astype(np.float32)),
            ):
                parts[key].append(value)
            log_finished_episodes(episodes, step, self.ep_return, reward, term, trunc, info)
            self.obs = next_obs
        batch = {k: np.concatenate(v) for k, v in parts.items()}
        return {"batch": batch, "episodes": episodes.items, "env_s": time.perf_counter() - t0}


@dataclass
class CollectStats:
    """What a run measured: wall time, transitions, learner updates and where the time went."""

    wall_s: float = 0.0
    transitions: int = 0
    updates: int = 0
    learn_s: float = 0.0  # learner busy updating
    wait_s: float = 0.0  # learner waiting for the actors' batches
    actor_env_s: float = 0.0  # summed over actors: stepping envs and acting
    rounds: int = 0
    syncs: int = 0

    def summary(self) -> dict[str, float]:
        return {
            "wall_s": round(self.wall_s, 2),
            "env_steps_per_s": round(self.transitions / self.wall_s, 1) if self.wall_s else 0.0,
            "updates_per_s": round(self.updates / self.wall_s, 1) if self.wall_s else 0.0,
            "transitions": self.transitions,
            "updates": self.updates,
            "rounds": self.rounds,
            "weight_syncs": self.syncs,
            "learner_busy": round(self.learn_s / self.wall_s, 3) if self.wall_s else 0.0,
            "learner_waiting": round(self.wait_s / self.wall_s, 3) if self.wall_s else 0.0,
        }


def round_steps(cfg: DQNConfig | DDPGConfig, ccfg: CollectConfig, n_envs: int) -> int:
    if ccfg.round_steps > 0:
        return ccfg.round_steps
    per_step = cfg.updates_per_env_step * ccfg.workers * n_envs
    return max(1, math.ceil(ccfg.sync_every / per_step)) if per_step > 0 else 1


def train_on_ray(
    algo: str,
    env_factory: EnvFactory,
    make_learner: Callable[[dict[str, Any]], DQNLearner | DDPGLearner],
    ccfg: CollectConfig,
    progress: bool = True,
    stats: CollectStats | None = None,
):
    """Train with ``ccfg.workers`` rollout actors; returns the checkpoint path.

    ``make_learner(info)`` builds the learner (resuming its checkpoint) once an actor has built
    its env and reported ``obs_dim``/``n_actions``/``perception_dim``, which the network needs.
    """
    if algo not in ("dqn", "ddpg"):
        raise ValueError(f"algo must be dqn or ddpg, got {algo!r}")
    if ccfg.workers < 1:
        raise ValueError(f"--workers must be at least 1 with --ray, got {ccfg.workers}")
    stats = stats if stats is not None else CollectStats()
    with ray_session(ccfg.address, num_cpus=max(ccfg.workers, 1)) as ray:
        have = cluster_cpus(ray)
        if have < ccfg.workers:
            raise ClusterError(
                f"--workers {ccfg.workers} needs {ccfg.workers} CPUs; the cluster has {have}"
            )
        return _train(ray, algo, env_factory, make_learner, ccfg, progress, stats)


def _train(ray, algo, env_factory, make_learner, ccfg, progress, stats):
    # The actors build their envs (worlds, perception, LL policy) while the learner waits for
    # the first to say what the network's input is.
    remote = ray.remote(num_cpus=1)(RolloutWorker)
    actors = [remote.remote(env_factory, i) for i in range(ccfg.workers)]
    info = ray.get(actors[0].describe.remote())
    learner = make_learner(info)
    learner.worlds = info["worlds"]  # every actor's env has the same worlds
    learner.reward = same_reward(learner.ckpt, learner.reward, info["reward"])
    cfg = learner.cfg
    net = learner.q if algo == "dqn" else learner.actor
    shape = _net_copy(algo, learner)
    n_actions = getattr(learner, "n_actions", 0)
    n_envs = ray.get([a.setup.remote(algo, cfg, shape, n_actions, learner.step) for a in actors])[0]
    steps = round_steps(cfg, ccfg, n_envs)
    stride = ccfg.workers * n_envs

    def weights_ref():
        stats.syncs += 1
        return ray.put({k: v.detach().clone() for k, v in net.state_dict().items()})

    def launch(base: int) -> tuple[list, int]:
        """Queue a round from global step ``base``; the last round stops at the budget."""
        stats.rounds += 1
        n = min(steps, math.ceil((cfg.total_steps - base) / stride))
        refs = [a.collect.remote(w_ref, base + i * n_envs, n, stride) for i, a in enumerate(actors)]
        return refs, n * stride

    bar = tqdm(
        total=cfg.total_steps,
        initial=learner.step,
        desc=f"{algo} {cfg.role} (ray, {ccfg.workers} workers)",
        unit="step",
        disable=not progress,
        mininterval=2.0,
    )
    t_start = time.perf_counter()
    w_ref, synced_at = weights_ref(), learner.updates
    current, size = launch(learner.step) if learner.step < cfg.total_steps else ([], 0)
    next_base = learner.step + size
    next_save = (learner.step // cfg.save_every + 1) * cfg.save_every
    while current:
        t0 = time.perf_counter()
        queued, queued_size = launch(next_base) if next_base < cfg.total_steps else ([], 0)
        next_base += queued_size
        results = ray.get(current)  # actor order: the buffer's order never depends on timing
        t1 = time.perf_counter()
        for res in results:
            b = res["batch"]
            learner.buffer.add(b["obs"], b["actions"], b["rewards"], b["next_obs"], b["discount"])
            for step, ret, outcome in res["episodes"]:
                learner.log.add(step, ret, outcome)
            stats.actor_env_s += res["env_s"]
        learner.step += size
        before = learner.updates
        learner.learn()
        t2 = time.perf_counter()
        if learner.updates - synced_at >= ccfg.sync_every:
            w_ref, synced_at = weights_ref(), learner.updates
        learner.wall += time.perf_counter() - t0
        stats.transitions += size
        stats.updates += learner.updates - before
        stats.wait_s += t1 - t0
        stats.learn_s += t2 - t1
        bar.update(size)
        if learner.log.returns:
            log = learner.log
            bar.set_postfix(ret=f"{log.recent_mean():.2f}", success=f"{log.recent_success():.2f}")
        if learner.step >= next_save:
            learner.save()
            next_save += cfg.save_every
        current, size = queued, queued_size
    stats.wall_s = time.perf_counter() - t_start
    bar.close()
    for a in actors:
        ray.kill(a)
    learner.save()
    return learner.ckpt


def _net_copy(algo: str, learner: DQNLearner | DDPGLearner) -> torch.nn.Module:
    """A fresh network of the learner's shape for an actor (its weights arrive with each round)."""
    if algo == "dqn":
        return QNet(learner.obs_scale, learner.n_actions, tuple(learner.cfg.hidden))
    return Actor(learner.obs_scale, learner.cfg.hidden)

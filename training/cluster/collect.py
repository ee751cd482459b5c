"""Experience collection on Ray rollout actors for the RL trainers: ``--ray ADDRESS --workers N``.

Ape-X's split (Horgan et al. 2018), with one learner: N rollout actors, each with its own
vectorised env (its own worlds and episode stream) and a copy of the policy network, step their
envs with exploration and send the transitions back; this process keeps the replay buffer and
the optimiser (``DQNLearner``/``DDPGLearner``, driven by the same loop,
``training.rl.off_policy.train_off_policy``, as in process), so the checkpoint, its resuming and
everything downstream are the same. :class:`RayCollector` is that loop's ``Collector``; each
actor steps its env with the loop's ``EnvRollout`` and acts with the learner's ``Explorer``.
The CLI passes :class:`RayCollection` to a trainer for ``--ray``.

Collection runs in rounds, so a run is reproducible for a fixed N and seed:

* round r: every actor makes ``round_steps`` vector steps with the weights it was handed, and
  the learner adds the N batches to the buffer in actor order (never in arrival order), then
  makes the updates owed (``updates_per_env_step`` per transition, as locally);
* the learner hands out new weights once it has made ``sync_every`` (K) updates since the last
  hand-out, checked when it queues a round; an actor pulls them at the start of that round;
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
from collections import deque
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.cluster.session import ClusterError, cluster_cpus, ray_session
from training.nets.checkpoint import trained_on
from training.rl.ddpg import DDPGConfig
from training.rl.dqn import DQNConfig
from training.rl.off_policy import (
    EnvFactory,
    EnvInfo,
    EnvRollout,
    Explorer,
    LoopStats,
    OffPolicyLearner,
    Rollout,
    describe,
    train_off_policy,
)


@dataclass
class CollectConfig:
    address: str = "local"
    workers: int = 2
    sync_every: int = 50  # K: learner updates between weight hand-outs
    round_steps: int = 0  # vector steps per actor per round; 0: sized so a round owes ~K updates


class RolloutWorker:
    """One rollout actor: its own env and rng; the network comes from the learner's weights."""

    def __init__(self, env_factory: EnvFactory, index: int) -> None:
        torch.set_num_threads(1)  # the actor's core is its own; more threads only contend
        self.env = env_factory(seed=index)  # reseeded by setup(): this seed is only a start
        self.index = index
        self.explorer: Explorer | None = None

    def describe(self) -> EnvInfo:
        return describe(self.env)

    def worlds(self, previous: dict[str, list[str]]) -> dict[str, list[str]]:
        return trained_on(self.env, previous)

    def setup(self, explorer: Explorer, seed: int, gamma: float, start_step: int) -> int:
        """Take the learner's exploring policy (over a network of its shape); seed by (seed,
        actor, step the run starts from: a resumed run sees new episodes); reset the env;
        returns its slots."""
        self.explorer = explorer
        self.rollout = EnvRollout(
            self.env, np.random.default_rng([seed, self.index, start_step]), gamma
        )
        return self.rollout.reset()

    def collect(
        self, weights: dict[str, torch.Tensor], base_step: int, n_steps: int, stride: int
    ) -> Rollout:
        """``n_steps`` vector steps with ``weights`` (``EnvRollout.run``)."""
        assert self.explorer is not None, "setup() first"
        self.explorer.net.load_state_dict(weights)
        return self.rollout.run(self.explorer, base_step, n_steps, stride)


@dataclass
class CollectStats(LoopStats):
    """The loop's figures and the rounds and weight hand-outs of the actors."""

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


class RayCollector:
    """``ccfg.workers`` rollout actors on the Ray cluster at ``ccfg.address``, each with its own
    ``env_factory(seed=index)``, collecting in rounds (the module docstring): the loop's
    ``Collector``. Entering connects and starts the actors (they build their envs, worlds,
    perception and LL policy, while the learner waits for the first to describe its env);
    leaving stops them and disconnects."""

    def __init__(
        self, env_factory: EnvFactory, ccfg: CollectConfig, stats: CollectStats | None = None
    ) -> None:
        if ccfg.workers < 1:
            raise ValueError(f"--workers must be at least 1 with --ray, got {ccfg.workers}")
        self.env_factory, self.ccfg = env_factory, ccfg
        self.stats = stats if stats is not None else CollectStats()
        self.label = f" (ray, {ccfg.workers} workers)"

    def __enter__(self) -> RayCollector:
        ccfg = self.ccfg
        with ExitStack() as stack:
            self.ray = ray = stack.enter_context(
                ray_session(ccfg.address, num_cpus=max(ccfg.workers, 1))
            )
            have = cluster_cpus(ray)
            if have < ccfg.workers:
                raise ClusterError(
                    f"--workers {ccfg.workers} needs {ccfg.workers} CPUs; the cluster has {have}"
                )
            remote = ray.remote(num_cpus=1)(RolloutWorker)
            self.actors = [remote.remote(self.env_factory, i) for i in range(ccfg.workers)]
            stack.callback(lambda: [ray.kill(a) for a in self.actors])
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def describe(self) -> EnvInfo:
        return self.ray.get(self.actors[0].describe.remote())

    def worlds(self, previous: dict[str, list[str]]) -> dict[str, list[str]]:
        """Every actor's worlds (each has its own env, so its own stream of homes)."""
        each = self.ray.get([a.worlds.remote(previous) for a in self.actors])
        trained = sorted({name for w in each for name in w["trained"]})
        return {"trained": trained, "selected": list(previous.get("selected", ()))}

    def start(self, learner: OffPolicyLearner) -> None:
        cfg = learner.cfg
        explorer = learner.explorer(learner.fresh_policy())
        setups = [a.setup.remote(explorer, cfg.seed, cfg.gamma, learner.step) for a in self.actors]
        self.n_envs = self.ray.get(setups)[0]
        self.round_steps = round_steps(cfg, self.ccfg, self.n_envs)
        self.stride = self.ccfg.workers * self.n_envs
        self.next_base = learner.step
        self.queued: deque[list[Any]] = deque()
        self.weights: Any = None
        self.synced_at = learner.updates

    def _hand_out(self, learner: OffPolicyLearner) -> None:
        self.stats.syncs += 1
        net = learner.policy
        self.weights = self.ray.put({k: v.detach().clone() for k, v in net.state_dict().items()})
        self.synced_at = learner.updates

    def _launch(self, total_steps: int) -> None:
        """Queue a round from global step ``next_base``; the last round stops at the budget."""
        self.stats.rounds += 1
        base, n_envs = self.next_base, self.n_envs
        n = min(self.round_steps, math.ceil((total_steps - base) / self.stride))
        self.queued.append(
            [
                a.collect.remote(self.weights, base + i * n_envs, n, self.stride)
                for i, a in enumerate(self.actors)
            ]
        )
        self.next_base += n * self.stride

    def collect(self, learner: OffPolicyLearner) -> list[Rollout]:
        """The oldest queued round's batches, in actor order (never in arrival order), after
        queueing the next round, so the actors collect while the learner updates."""
        total = learner.cfg.total_steps
        if self.weights is None or learner.updates - self.synced_at >= self.ccfg.sync_every:
            self._hand_out(learner)
        if not self.queued:  # the first round
            self._launch(total)
        if self.next_base < total:
            self._launch(total)
        return self.ray.get(self.queued.popleft())


@dataclass(frozen=True)
class RayCollection:
    """The trainers' ``collect`` for ``--ray``: a :class:`RayCollector` for their env factory
    (the actors seed their envs by their index, so the run's seed is the learner config's)."""

    ccfg: CollectConfig

    def __call__(self, env_factory: EnvFactory, seed: int) -> RayCollector:
        return RayCollector(env_factory, self.ccfg)


def train_on_ray(
    algo: str,
    env_factory: EnvFactory,
    make_learner: Callable[[EnvInfo], OffPolicyLearner],
    ccfg: CollectConfig,
    progress: bool = True,
    stats: CollectStats | None = None,
) -> Path:
    """Train with ``ccfg.workers`` rollout actors; returns the checkpoint path.

    ``make_learner(info)`` builds the learner (resuming its checkpoint) once an actor has built
    its env and reported ``obs_dim``/``n_actions``/``perception_dim``, which the network needs;
    ``algo`` ("dqn" or "ddpg") names the learner it must build.
    """
    if algo not in ("dqn", "ddpg"):
        raise ValueError(f"algo must be dqn or ddpg, got {algo!r}")
    stats = stats if stats is not None else CollectStats()

    def learner(info: EnvInfo) -> OffPolicyLearner:
        built = make_learner(info)
        if built.algo != algo:
            raise ValueError(f"train_on_ray({algo!r}) got a {built.algo} learner")
        return built

    with RayCollector(env_factory, ccfg, stats) as collector:
        return train_off_policy(learner, collector, progress, stats)

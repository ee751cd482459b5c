"""The off-policy loop DDPG and DQN share, split as stable-baselines3 splits its
``OffPolicyAlgorithm``: the algorithm (:class:`OffPolicyLearner`'s subclasses) supplies its
networks, how it acts and one gradient update; the loop (:func:`train_off_policy`) owns stepping
the envs, the replay buffer, the update cadence, the episode log, resuming and the checkpoint
cadence.

Transitions come from a :class:`Collector`. :class:`LocalCollector` steps one vectorised env in
this process, one vector step per round, acting with the learner's own network and rng;
``training.cluster.collect.RayCollector`` steps one env on each Ray rollout actor, in rounds,
with copies of the network. Both step their envs with :class:`EnvRollout`, so a transition is
made the same way wherever it is made. The trainers take a :data:`Collection` (how to make a
collector from an env factory) from their caller, which picks one (the CLI: ``--ray``), so
nothing below the cluster layer needs Ray.

The env is any vectorised env with ``obs_dim``, ``reset(seed) -> obs`` and ``step(actions) ->
obs, reward, terminated, truncated, info`` that auto-resets finished slots and puts their
terminal observations in ``info["final_obs"]`` at ``info["done_idx"]``. A step whose action
spans k ticks (an SMDP step) may report k in ``info["discount_steps"]`` (the discount is then
gamma^k); the project's envs report none, so each of their steps discounts by gamma.
"""

from __future__ import annotations

import abc
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, TypedDict

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from pew_runtime.contract.spec import Spec
from training.curves import EpisodeLog, plot_learning_curve
from training.nets.checkpoint import (
    read_checkpoint,
    reward_of,
    same_reward,
    save_checkpoint,
    trained_on,
)
from training.rl.replay import ReplayBuffer, log_finished_episodes, next_obs_for_replay
from training.threads import set_threads


class VecEnv(Protocol):
    obs_dim: int

    def reset(self, seed: int | None = None) -> np.ndarray: ...
    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]: ...


EnvFactory = Callable[..., Any]  # (seed=int) -> a VecEnv


class EnvInfo(TypedDict):
    """What a learner's networks and checkpoint need to know of the env before it is built."""

    obs_dim: int
    n_actions: int  # 0 for continuous actions
    perception_dim: int  # the HL env's perception features; 0 without
    worlds: dict[str, list[str]]  # the checkpoint's ``worlds`` entry (``trained_on``)
    reward: dict[str, float]  # its ``reward`` entry (``reward_of``)


def describe(env: Any) -> EnvInfo:
    return {
        "obs_dim": int(env.obs_dim),
        "n_actions": int(getattr(env, "n_actions", 0) or 0),  # a continuous gym env says None
        "perception_dim": int(getattr(getattr(env, "perception", None), "dim", 0)),
        "worlds": trained_on(env),
        "reward": reward_of(env),
    }


class Explorer(Protocol):
    """An algorithm's exploring policy: actions for a batch of observations at a global step.
    Picklable, so a Ray rollout actor acts with the same code; ``net`` is the network it reads
    (the learner's own, or an actor's copy that is handed the learner's weights)."""

    net: nn.Module

    def __call__(
        self, obs: np.ndarray, step: int, rng: np.random.Generator, env: Any
    ) -> np.ndarray: ...


@dataclass
class Rollout:
    """Transitions in the replay buffer's layout (``obs``, ``actions``, ``rewards``,
    ``next_obs``, ``discount``), the episodes that finished in them as ``(step, return,
    outcome)``, and the seconds spent stepping the env and acting."""

    batch: dict[str, np.ndarray]
    episodes: list[tuple[int, float, str]]
    env_s: float

    @property
    def size(self) -> int:
        return len(self.batch["rewards"])


class EpisodeList:
    """Takes the episodes ``log_finished_episodes`` finds, for a :class:`Rollout`."""

    def __init__(self) -> None:
        self.items: list[tuple[int, float, str]] = []

    def add(self, step: int, ret: float, outcome: str) -> None:
        self.items.append((step, ret, outcome))


class EnvRollout:
    """One vectorised env stepped with exploration: its current observations, the returns of
    its running episodes and the rng that acts (and reset it)."""

    def __init__(self, env: Any, rng: np.random.Generator, gamma: float) -> None:
        self.env, self.rng, self.gamma = env, rng, gamma

    def reset(self) -> int:
        """Reset the env (seeded from the rng); returns its number of slots."""
        self.obs = self.env.reset(seed=int(self.rng.integers(2**31)))
        self.ep_return = np.zeros(len(self.obs))
        return len(self.obs)

    def run(self, act: Explorer, base_step: int, n_steps: int, stride: int) -> Rollout:
        """``n_steps`` vector steps; step k counts as global step ``base_step + k * stride``
        (for the exploration schedule and the episode log)."""
        n_envs = len(self.obs)
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ReplayBuffer.FIELDS}
        episodes = EpisodeList()
        t0 = time.perf_counter()
        for k in range(n_steps):
            step = base_step + k * stride
            obs = self.obs
            actions = act(obs, step, self.rng, self.env)
            next_obs, reward, term, trunc, info = self.env.step(actions)
            k_steps = info.get("discount_steps", np.ones(n_envs))
            discount = (self.gamma**k_steps) * (1.0 - term.astype(np.float32))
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
        return Rollout(batch, episodes.items, time.perf_counter() - t0)


class OffPolicyLearner(abc.ABC):
    """Everything of an off-policy run but the env: the networks (a subclass's), the replay
    buffer, the episode log, the counters, the rng that samples (and, in this process, acts),
    resuming and saving. A subclass builds its networks and its ``buffer``, then calls
    :meth:`resume`; it supplies ``policy`` (the deployable network), ``fresh_policy``,
    ``explorer``, ``update``, ``net_kwargs`` and ``train_state``/``load_train_state``."""

    algo: ClassVar[str]  # "ddpg" / "dqn": the progress bar's name
    title: ClassVar[str]  # the learning curve's
    buffer: ReplayBuffer

    def __init__(self, cfg: Any, spec: Spec, obs_scale: torch.Tensor) -> None:
        set_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.cfg, self.spec, self.obs_scale = cfg, spec, obs_scale
        self.rng = np.random.default_rng(cfg.seed)
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt = self.out / "checkpoint.pt"
        self.log = EpisodeLog()
        self.step, self.updates, self.wall = 0, 0, 0.0
        # The checkpoint's ``worlds`` entry: set from the collector by the loop.
        self.worlds: dict[str, list[str]] = {"trained": [], "selected": []}
        self.reward: dict[str, float] = {}  # the ``reward`` entry, likewise

    # -- what an algorithm supplies ------------------------------------------------------------

    @property
    @abc.abstractmethod
    def policy(self) -> nn.Module:
        """The network the checkpoint deploys, which acts in this process."""

    @abc.abstractmethod
    def fresh_policy(self) -> nn.Module:
        """A new network of ``policy``'s shape (a rollout actor's, handed the weights)."""

    @abc.abstractmethod
    def explorer(self, net: nn.Module) -> Explorer:
        """The exploring policy, reading ``net``."""

    @abc.abstractmethod
    def update(self, batch: dict[str, np.ndarray]) -> None:
        """One gradient update from a replay batch (``self.updates`` counts the ones before)."""

    @abc.abstractmethod
    def net_kwargs(self) -> dict[str, Any]:
        """The checkpoint's ``net``: what rebuilds ``policy``'s shape."""

    @abc.abstractmethod
    def train_state(self) -> dict[str, Any]:
        """The algorithm's part of the checkpoint's ``train_state`` (targets, optimisers)."""

    @abc.abstractmethod
    def load_train_state(self, state: dict[str, Any]) -> None:
        """Load ``policy`` and the algorithm's part of ``train_state`` from a checkpoint."""

    def start_fresh(self) -> None:  # noqa: B027 (a hook: most algorithms need nothing here)
        """Called instead of loading when the run has no checkpoint yet."""

    @property
    def x_label(self) -> str:
        """The learning curve's x axis."""
        return "environment steps"

    # -- what the loop uses --------------------------------------------------------------------

    def resume(self) -> None:
        """Load the run's checkpoint when there is one (a resumed run samples and acts from an
        rng seeded by (seed, step), so it sees new episodes)."""
        if not self.ckpt.exists():
            self.start_fresh()
            return
        state = read_checkpoint(self.ckpt)
        self.load_train_state(state)
        ts = state["train_state"]
        self.buffer.load(ts["buffer"])
        self.log = EpisodeLog.from_state(ts["log"])
        self.reward = dict(state.get("reward", {}))
        self.step, self.updates, self.wall = state["step"], ts["updates"], state["wall_s"]
        self.rng = np.random.default_rng([self.cfg.seed, self.step])

    def add(self, rollout: Rollout) -> None:
        self.buffer.add(**rollout.batch)
        for step, ret, outcome in rollout.episodes:
            self.log.add(step, ret, outcome)

    def learn(self) -> None:
        """The updates owed for the env steps so far (``updates_per_env_step`` per step)."""
        cfg = self.cfg
        if self.step < cfg.learning_starts:
            return
        n_updates = int(self.step * cfg.updates_per_env_step) - self.updates
        for _ in range(max(n_updates, 0)):
            self.update(self.buffer.sample(self.rng, cfg.batch_size))
            self.updates += 1

    def save(self) -> None:
        cfg = self.cfg
        save_checkpoint(
            self.ckpt,
            role=cfg.role,
            model=self.policy,
            net=self.net_kwargs(),
            spec=self.spec,
            config=dataclasses.asdict(cfg),
            step=self.step,
            wall_s=self.wall,
            worlds=self.worlds,
            reward=self.reward,
            train_state={
                **self.train_state(),
                "buffer": self.buffer.state(),
                "updates": self.updates,
                "log": self.log.state(),
            },
        )
        plot_learning_curve(
            self.log,
            self.out / "learning_curve.png",
            f"{self.title} {cfg.role}",
            x_label=self.x_label,
        )


class Collector(Protocol):
    """Where a learner's transitions come from (a context manager: it holds envs, or actors)."""

    label: str  # added to the progress bar's name

    def __enter__(self) -> Collector: ...
    def __exit__(self, *exc: object) -> None: ...
    def describe(self) -> EnvInfo: ...
    def worlds(self, previous: dict[str, list[str]]) -> dict[str, list[str]]:
        """The checkpoint's ``worlds``: every world the envs ran in so far, and ``previous``'s."""
        ...

    def start(self, learner: OffPolicyLearner) -> None:
        """Reset the envs for ``learner`` (built, resumed) before the first ``collect``."""
        ...

    def collect(self, learner: OffPolicyLearner) -> list[Rollout]:
        """The next transitions from ``learner.step`` on, in the order the buffer takes them."""
        ...


# (env factory, seed) -> a collector: how a trainer collects; the caller picks it.
Collection = Callable[[EnvFactory, int], Collector]


class LocalCollector:
    """One vectorised env in this process, one vector step per ``collect``, acting with the
    learner's own network and rng (which its updates sample from too)."""

    label = ""

    def __init__(self, env: Any, close_env: bool = False) -> None:
        self.env, self.close_env = env, close_env

    def __enter__(self) -> LocalCollector:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.close_env:
            self.env.close()

    def describe(self) -> EnvInfo:
        return describe(self.env)

    def worlds(self, previous: dict[str, list[str]]) -> dict[str, list[str]]:
        return trained_on(self.env, previous)  # a streamed env's homes grow

    def start(self, learner: OffPolicyLearner) -> None:
        self.rollout = EnvRollout(self.env, learner.rng, learner.cfg.gamma)
        self.act = learner.explorer(learner.policy)
        self.rollout.reset()

    def collect(self, learner: OffPolicyLearner) -> list[Rollout]:
        return [self.rollout.run(self.act, learner.step, 1, 0)]


def local_collector(env_factory: EnvFactory, seed: int) -> LocalCollector:
    """The default :data:`Collection`: the env ``env_factory(seed=seed)``, closed at the end."""
    return LocalCollector(env_factory(seed=seed), close_env=True)


@dataclass
class LoopStats:
    """What a run measured: wall time, transitions, learner updates and where the time went."""

    wall_s: float = 0.0
    transitions: int = 0
    updates: int = 0
    learn_s: float = 0.0  # learner busy updating
    wait_s: float = 0.0  # learner waiting for transitions (in process: stepping the env)
    actor_env_s: float = 0.0  # summed over the envs: stepping them and acting


def train_off_policy(
    make_learner: Callable[[EnvInfo], OffPolicyLearner],
    collector: Collector,
    progress: bool = True,
    stats: LoopStats | None = None,
) -> Path:
    """Train until ``cfg.total_steps`` (resuming from ``cfg.out/checkpoint.pt`` when present);
    returns the checkpoint. ``make_learner(info)`` builds the learner once the collector has
    said what its env is (the network's input size and the HL's perception need it)."""
    stats = stats if stats is not None else LoopStats()
    info = collector.describe()
    learner = make_learner(info)
    cfg, log = learner.cfg, learner.log
    learner.worlds = collector.worlds(learner.worlds)
    learner.reward = same_reward(learner.ckpt, learner.reward, info["reward"])
    collector.start(learner)
    bar = tqdm(
        total=cfg.total_steps,
        initial=learner.step,
        desc=f"{learner.algo} {cfg.role}{collector.label}",
        unit="step",
        disable=not progress,
        mininterval=2.0,
    )
    t_start = time.perf_counter()
    next_save = (learner.step // cfg.save_every + 1) * cfg.save_every
    while learner.step < cfg.total_steps:
        t0 = time.perf_counter()
        rollouts = collector.collect(learner)
        t1 = time.perf_counter()
        size = 0
        for rollout in rollouts:
            learner.add(rollout)
            size += rollout.size
            stats.actor_env_s += rollout.env_s
        learner.step += size
        before = learner.updates
        learner.learn()
        t2 = time.perf_counter()
        learner.wall += t2 - t0
        stats.transitions += size
        stats.updates += learner.updates - before
        stats.wait_s += t1 - t0
        stats.learn_s += t2 - t1
        bar.update(size)
        if log.returns:
            bar.set_postfix(ret=f"{log.recent_mean():.2f}", success=f"{log.recent_success():.2f}")
        if learner.step >= next_save:
            learner.worlds = collector.worlds(learner.worlds)
            learner.save()
            next_save += cfg.save_every
    stats.wall_s = time.perf_counter() - t_start
    bar.close()
    learner.worlds = collector.worlds(learner.worlds)
    learner.save()
    return learner.ckpt

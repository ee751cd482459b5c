"""What the vectorised training envs share: robots in world slots, stepped together.

An env runs ``n_envs`` robots, slot k in the world ``worlds[world_of[k]]``. Which world a slot's
next episode runs in (fixed worlds side by side or in turn, or a stream of fresh homes) is
:class:`training.worlds.slots.WorldSlots`'s business; every robot's lidar and contact run in
its own world in one kernel call each (``sim_bridge.grid.multi_grid``), its motion through the
actuation model (``sim_bridge.grid.actuation``).

:class:`SlotVecEnv` holds the slots and each robot's state (pose, goal, wheel speeds, scan,
episode time and path), moves robots one control period, and runs the step contract::

    obs, reward, terminated, truncated, info = env.step(actions)

(n,) arrays for every robot. Robots whose episode ended this step are ``info["done_idx"]``,
their last observation ``info["final_obs"]``; each starts its next episode in place, and
``obs`` holds the new episode's first observation for them.

:class:`GoalVecEnv` adds episodes from a start pose to a goal (the HL and flat envs): each drawn
in its slot's next world at a distance in ``distance_band``, or taken in order from an
evaluation's task list; the ended episodes' records in ``info["episodes"]``; once a task list
runs dry, slots go idle (``alive``) and ``info["exhausted"]`` says so.

A subclass is its task: what it observes (:meth:`SlotVecEnv.observe`), what an action does and
what it earns (:meth:`SlotVecEnv._act`), and, for the LL env's subgoal episodes, how an episode
starts (:meth:`SlotVecEnv._start`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from pew_runtime.contract.spec import Spec
from sim_bridge.grid.actuation import Actuation, ActuationConfig
from sim_bridge.grid.multi_grid import MultiGrid
from sim_bridge.worlds.reachability import sample_start_goal
from training.worlds.nav_worlds import NavWorld, load_nav_worlds
from training.worlds.slots import WorldSlots
from training.worlds.stream import WorldStream

StepResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]
ActResult = tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]  # reward, term, trunc, info


class SlotEnvConfig(Protocol):
    """The fields of an env config (HLEnvConfig, FlatEnvConfig, LLEnvConfig) the base reads."""

    n_envs: int
    world_seeds: tuple[int, ...]
    sequence_episodes: int
    actuation: ActuationConfig
    collision_margin_m: float


class GoalEnvConfig(SlotEnvConfig, Protocol):
    distance_band: tuple[float, float]
    geodesics: bool


@dataclass
class Task:
    """One episode: start pose and goal (for evaluation, a fixed list of these)."""

    world: int
    start: tuple[float, float, float]
    goal: tuple[float, float]
    geodesic: float = float("nan")


class SlotVecEnv:
    """``n_envs`` robots in world slots; see the module docstring.

    The worlds: ``slots``, the env's world slots built by their owner
    (``training.worlds.slots.Worlds.slots``); or ``worlds`` (the fixed worlds, or with ``stream``
    one starting world per slot) with the config's ``sequence_episodes``; or, with neither, the
    config's ``world_seeds``.
    """

    # Whether episodes are drawn on each world's WorldMap (start-goal pairs); the LL env samples
    # its poses from the grid and builds none.
    needs_maps = True

    def __init__(
        self,
        cfg: SlotEnvConfig,
        spec: Spec,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
        slots: WorldSlots | None = None,
    ) -> None:
        self.cfg, self.spec = cfg, spec
        n = cfg.n_envs
        if slots is None:
            worlds = worlds if worlds is not None else load_nav_worlds(cfg.world_seeds, spec)
            slots = WorldSlots(
                worlds, n, spec, stream, cfg.sequence_episodes, with_maps=self.needs_maps
            )
        elif worlds is not None or stream is not None or cfg.sequence_episodes:
            raise ValueError(
                "slots are the env's worlds already: give no worlds, stream or sequence_episodes"
            )
        elif len(slots.world_of) != n:
            raise ValueError(f"{len(slots.world_of)} world slots for {n} robots")
        elif self.needs_maps and not slots.with_maps:
            raise ValueError("this env draws start-goal pairs: its slots need their maps")
        elif slots.on_swap:  # an env's listeners: two envs would move each other's robots
            raise ValueError("these world slots belong to another env already")
        self.slots = slots
        # Views of the slots' lists: they change in place when a slot moves to a new world.
        self.worlds, self.maps, self.world_of = slots.worlds, slots.maps, slots.world_of
        self.grids = MultiGrid([w.backend for w in self.worlds])
        self.slots.on_swap.append(lambda i, nav: self.grids.set(i, nav.backend))
        self.rng = np.random.default_rng(seed)
        self.poses = np.zeros((n, 3))
        self.goals = np.zeros((n, 2))
        self.wheels = np.zeros((n, 2))  # actual wheel speeds, as odometry reports them
        # Its own generator: the ideal robot draws nothing, so its runs replay exactly.
        self.actuation = Actuation(cfg.actuation, n, spec, np.random.default_rng([seed, 1]))
        self.scans = np.zeros((n, spec.lidar.beams), dtype=np.float32)
        self.time = np.zeros(n)  # this episode's simulated seconds
        self.path = np.zeros(n)  # and metres driven

    @property
    def worlds_seen(self) -> set[str]:
        return self.slots.seen

    def close(self) -> None:
        """Stop the world stream, if any."""
        if self.slots.stream is not None:
            self.slots.stream.close()

    # ------------------------------------------------------------------------------- episodes
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start every slot's episode; ``seed`` reseeds the episode draws."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._start(np.arange(self.cfg.n_envs))
        return self.observe()

    def _start(self, idx: np.ndarray) -> np.ndarray:
        """Start the next episode in slots ``idx``; returns the slots that started one."""
        raise NotImplementedError

    def _end_episodes(self, done: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Slots ``done`` ended their episodes: what ``info`` says of them, then their next
        episodes; returns the slots that started one."""
        return self._start(done)

    def _stop(self, idx: np.ndarray) -> None:
        """Robots ``idx`` stand still (a fresh episode; draws a randomised robot's dynamics)."""
        self.wheels[idx] = 0.0
        self.actuation.reset(idx)

    def _scan(self, idx: np.ndarray) -> None:
        # MultiGrid's serial kernel even for one robot: a world's own cast is a parallel
        # region, whose thread wake-up costs more than one robot's scan (the same ranges).
        if len(idx):
            self.scans[idx] = self.grids.cast(self.world_of[idx], self.poses[idx])

    # ---------------------------------------------------------------------------------- steps
    def observe(self, idx: np.ndarray | None = None) -> np.ndarray:
        """(len(idx), obs_dim) float32 observations of robots ``idx`` (default: all)."""
        raise NotImplementedError

    def _act(self, actions: np.ndarray) -> ActResult:
        """Carry out one step's ``actions``: (reward, terminated, truncated, info)."""
        raise NotImplementedError

    def step(self, actions: np.ndarray) -> StepResult:
        """``actions`` (n, ...) -> obs, reward, terminated, truncated, info (module docstring)."""
        reward, terminated, truncated, info = self._act(actions)
        obs = self.observe()
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            info["done_idx"] = done
            info["final_obs"] = obs[done].copy()
            started = self._end_episodes(done, info)
            if len(started):
                obs[started] = self.observe(started)
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _move(self, idx: np.ndarray, wheels: np.ndarray) -> np.ndarray:
        """Advance robots ``idx`` one control period under wheel commands ``wheels``
        (len(idx), 2); returns their collision flags."""
        dt = self.spec.control.ll_period_s
        before = self.poses[idx, :2].copy()
        # Kinematics do not depend on the world; lidar and contact run for every robot in its
        # own world in one call each.
        backend = self.worlds[0].backend
        self.poses[idx] = self.actuation.move(backend, self.poses[idx], wheels, idx, dt)
        where = self.world_of[idx]
        self.scans[idx] = self.grids.cast(where, self.poses[idx])
        collided = self.grids.collides(
            where, self.poses[idx, :2], margin=self.cfg.collision_margin_m
        )
        self.path[idx] += np.hypot(*(self.poses[idx, :2] - before).T)
        self.wheels[idx] = self.actuation.wheels(idx)
        self.time[idx] += dt
        return collided


class GoalVecEnv(SlotVecEnv):
    """Episodes from a start pose to a goal; see the module docstring."""

    cfg: GoalEnvConfig

    def __init__(
        self,
        cfg: GoalEnvConfig,
        spec: Spec,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
        slots: WorldSlots | None = None,
    ) -> None:
        super().__init__(cfg, spec, seed, worlds, stream, slots)
        n = cfg.n_envs
        self.geodesic = np.zeros(n)  # this episode's shortest path (nan: not computed)
        self.tasks: list[Task] | None = None
        # False for slots left idle once an evaluation's task list runs dry.
        self.alive = np.ones(n, dtype=bool)
        self.trajectories: list[list[tuple[float, float]]] = [[] for _ in range(n)]

    def reset(self, seed: int | None = None, tasks: list[Task] | None = None) -> np.ndarray:
        """Start every slot; with ``tasks`` (evaluation), slots take tasks from the list in order
        and the env reports ``info["exhausted"]`` once it runs dry."""
        self.tasks = list(tasks) if tasks is not None else None
        self.alive[:] = True
        return super().reset(seed)

    def draw_task(self, world: int) -> Task:
        """A start-goal pair in world ``world`` at a distance in the config's band."""
        band, geodesic = self.cfg.distance_band, self.cfg.geodesics
        pair = sample_start_goal(self.maps[world], self.rng, band, n=1, geodesic=geodesic)[0]
        return Task(world, (*pair.start, pair.yaw), pair.goal, pair.geodesic)

    def _start(self, idx: np.ndarray) -> np.ndarray:
        started = []
        for k in idx:
            if self.tasks is not None and not self.tasks:
                self.alive[k] = False
                continue
            if self.tasks is not None:
                task = self.tasks.pop(0)
            else:
                task = self.draw_task(self.slots.next_episode(k))
            self._begin(k, task)
            started.append(k)
        return np.asarray(started, dtype=np.int64)

    def _begin(self, k: int, task: Task) -> None:
        """Slot ``k`` starts ``task``, the robot at rest."""
        self.world_of[k] = task.world
        self.poses[k] = task.start
        self.goals[k] = task.goal
        self.geodesic[k] = task.geodesic
        self._stop(np.array([k]))
        self.time[k] = 0.0
        self.path[k] = 0.0
        self._scan(np.array([k]))
        self.trajectories[k] = [tuple(task.start[:2])]

    def _end_episodes(self, done: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        info["episodes"] = [self._episode_record(k, info["outcome"][k]) for k in done]
        started = self._start(done)
        info["exhausted"] = self.tasks is not None and not self.tasks
        return started

    def _episode_record(self, k: int, outcome: str) -> dict[str, Any]:
        """Slot ``k``'s episode, ended with ``outcome``, for the evaluation records."""
        return {
            "world": int(self.world_of[k]),
            "outcome": str(outcome),
            "time_s": float(self.time[k]),
            "path_length_m": float(self.path[k]),
            "geodesic_m": float(self.geodesic[k]),
            "goal": tuple(self.goals[k]),
            "trajectory": list(self.trajectories[k]),
        }

    def _trace(self, idx: np.ndarray) -> None:
        """Robots ``idx`` add where they now stand to their trajectories."""
        for k in idx:
            self.trajectories[k].append((self.poses[k, 0], self.poses[k, 1]))

"""High-level navigation task (paper III-B): pick one of 23 subgoals per decision.

A grid action (0..8) hands the subgoal to the frozen LL policy, which drives until the subgoal
is reached, the robot collides, or the subgoal timeout T passes; a rotation action (9..22)
turns in place with the deterministic controller the runtime also uses. Reward eq. 6:
``r_arrive`` at the final target, ``r_collision`` on contact (episode ends), ``r_overtime`` when
the LL misses T, else the approach ``d_{t-1} - d_t`` to the final target for grid actions and
``-c_r |7 theta / pi|`` for rotations. State ``[beams || goal polar || perception]``.

One ``step`` is one decision for every robot. Robots execute their subgoals in lockstep on the
grid backend; a robot that finishes early waits for the others (simple, and the waste is
bounded by T). Every method gets the same episode limit in simulated seconds. Which world a
slot's next episode runs in (fixed, in turn, or a stream of fresh homes) is
:class:`training.worlds.slots.WorldSlots`'s business.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pew_runtime.contract.controllers import RotationTask
from pew_runtime.contract.navigation import (
    SubgoalEnd,
    decode_action,
    goal_end,
    subgoal_end,
    time_up,
)
from pew_runtime.contract.observation import polar, policy_beams
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import Actuation, ActuationConfig
from sim_bridge.grid.multi_grid import MultiGrid
from sim_bridge.worlds.reachability import sample_start_goal
from training.envs.episodes import behaviour_counts
from training.envs.fast_obs import ll_observation_rows
from training.envs.hl_rollout import END_NAMES, run_subgoals
from training.envs.perception import NoPerception, Perception
from training.nets.fast_policy import CompiledMLP
from training.worlds.nav_worlds import NavWorld, load_nav_worlds, policy_world_seeds
from training.worlds.slots import WorldSlots
from training.worlds.stream import WorldStream

LLPolicy = Callable[[np.ndarray], np.ndarray]  # LL observations (n, 44) -> actions in [-1, 1]
# Episode time is a float sum of 0.1 s ticks (1200 of them make 119.99999999999746), so the
# limit is compared with a tolerance: 120 s means 1200 ticks, as on the sim bridge.
TIME_EPS_S = 1e-6


@dataclass
class HLEnvConfig:
    n_envs: int = 16
    world_seeds: tuple[int, ...] = field(default_factory=lambda: policy_world_seeds(10))
    distance_band: tuple[float, float] = (2.0, 10.0)
    episode_time_s: float = 120.0
    r_arrive: float = 20.0
    r_collision: float = -3.0
    r_overtime: float = -3.0
    c_r: float = 0.05
    # > 0: the fixed worlds in turn, this many episodes each (the paper's sequential training)
    sequence_episodes: int = 0
    # How wheel commands become motion (sim_bridge.grid.actuation); the default is the ideal robot.
    actuation: ActuationConfig = field(default_factory=ActuationConfig)
    # > 0: also a collision when the body comes this near an occupied cell. The bridge's
    # pybullet robot touches boxes in about half the poses 0-1 cm from the grid's cells
    # (benchmarks/sim_gap.py), which the grid's overlap test never counts.
    collision_margin_m: float = 0.0
    # Each drawn task's geodesic, for the episode records' SPL: a Dijkstra over the home per
    # episode. Training reads no SPL and turns it off (training.methods.build_hl_env).
    geodesics: bool = True


def check_collision_margin(margin_m: float) -> None:
    """The margin of ``collision_margin_m`` (the env configs, evaluation, ``ll-eval``)."""
    if not 0.0 <= margin_m < 0.5:
        raise ValueError(f"collision margin must be in [0, 0.5) m, got {margin_m}")


@dataclass
class Task:
    """One episode: start pose and goal (for evaluation, a fixed list of these)."""

    world: int
    start: tuple[float, float, float]
    goal: tuple[float, float]
    geodesic: float = float("nan")


class HLVecEnv:
    def __init__(
        self,
        cfg: HLEnvConfig,
        ll_policy: LLPolicy,
        perception: Perception | None = None,
        spec: Spec = DEFAULT_SPEC,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
    ) -> None:
        """``worlds``: the fixed worlds, or with ``stream`` one starting world per slot (see
        :class:`training.worlds.slots.WorldSlots`)."""
        self.cfg, self.spec, self.ll_policy = cfg, spec, ll_policy
        self.perception = perception or NoPerception()
        worlds = worlds if worlds is not None else load_nav_worlds(cfg.world_seeds, spec)
        n = cfg.n_envs
        self.slots = WorldSlots(worlds, n, spec, stream, cfg.sequence_episodes)
        # Views of the slots' lists: they change in place when a slot moves to a new world.
        self.worlds, self.maps = self.slots.worlds, self.slots.maps
        self.world_of = self.slots.world_of
        self.grids = MultiGrid([w.backend for w in self.worlds])
        self.slots.on_swap.append(lambda i, nav: self.grids.set(i, nav.backend))
        set_world = getattr(self.perception, "set_world", None)
        if set_world is not None:
            self.slots.on_swap.append(set_world)
        # The constants training.envs.hl_rollout.run_subgoals reads, once.
        lidar, robot, control = spec.lidar, spec.robot, spec.control
        self._lidar_table = np.concatenate(
            [
                [lidar.beams // lidar.policy_beams, lidar.range_min, lidar.range_max],
                [lidar.angle_min, lidar.angle_increment],
                np.cos(self.grids.beam_angles),  # as the backends compute their beams'
                np.sin(self.grids.beam_angles),
            ]
        )
        self._robot_table = np.array(
            [
                robot.wheel_radius,
                robot.wheel_separation,
                robot.max_wheel_speed,
                robot.max_angular_speed,
                robot.body_radius + cfg.collision_margin_m,  # as MultiGrid.collides adds it
            ]
        )
        self._rules_table = np.array(
            [
                control.goal_radius,
                control.subgoal_radius,
                control.subgoal_timeout_s,
                control.rotation_tolerance_rad,
                control.ll_period_s,
                cfg.episode_time_s,
            ]
        )
        self.rng = np.random.default_rng(seed)
        self.n_actions = spec.subgoals.n_actions
        self.obs_dim = spec.lidar.policy_beams + 2 + self.perception.dim
        self.poses = np.zeros((n, 3))
        self.goals = np.zeros((n, 2))
        self.wheels = np.zeros((n, 2))  # actual wheel speeds, as odometry reports them
        # Its own generator: the ideal robot draws nothing, so old runs replay exactly.
        self.actuation = Actuation(cfg.actuation, n, spec, np.random.default_rng([seed, 1]))
        self.scans = np.zeros((n, spec.lidar.beams), dtype=np.float32)
        self.time = np.zeros(n)
        self.path = np.zeros(n)
        self.geodesic = np.zeros(n)
        self.tasks: list[Task] | None = None
        # False for slots left idle once an evaluation's task list runs dry.
        self.alive = np.ones(n, dtype=bool)
        # Each slot's previous HL action in this episode, -1 before the first (for
        # navigation.turn_back_mask).
        self.last_action = np.full(n, -1, dtype=np.int64)
        self.trajectories: list[list[tuple[float, float]]] = [[] for _ in range(n)]
        self.subgoal_log: list[list[tuple[float, float]]] = [[] for _ in range(n)]
        # Per slot, this episode's HL actions and how each subgoal ended: the behaviour counts
        # of the evaluation records (training.envs.episodes.behaviour_counts).
        self.action_log: list[list[int]] = [[] for _ in range(n)]
        self.end_log: list[list[str]] = [[] for _ in range(n)]

    # ------------------------------------------------------------------------------- episodes
    def draw_task(self, world: int) -> Task:
        cfg = self.cfg
        band, geodesic = cfg.distance_band, cfg.geodesics
        pair = sample_start_goal(self.maps[world], self.rng, band, n=1, geodesic=geodesic)[0]
        return Task(world, (*pair.start, pair.yaw), pair.goal, pair.geodesic)

    def _begin(self, k: int, task: Task) -> None:
        self.last_action[k] = -1
        self.world_of[k] = task.world
        self.poses[k] = task.start
        self.goals[k] = task.goal
        self.geodesic[k] = task.geodesic
        self.wheels[k] = 0.0
        self.actuation.reset(np.array([k]))
        self.time[k] = 0.0
        self.path[k] = 0.0
        # MultiGrid's serial kernel: the world's own cast is a parallel region, whose
        # thread wake-up costs more than one robot's scan (the same ranges, tested).
        self.scans[k] = self.grids.cast(self.world_of[k : k + 1], self.poses[k : k + 1])[0]
        self.trajectories[k] = [tuple(task.start[:2])]
        self.subgoal_log[k] = []
        self.action_log[k] = []
        self.end_log[k] = []

    def _next_task(self, k: int) -> Task:
        if self.tasks is not None:
            return self.tasks.pop(0)
        return self.draw_task(self.slots.next_episode(k))

    @property
    def worlds_seen(self) -> set[str]:
        return self.slots.seen

    def close(self) -> None:
        """Stop the world stream and the renderer's pybullet scenes."""
        if self.slots.stream is not None:
            self.slots.stream.close()
        renderer = getattr(self.perception, "renderer", None)
        if renderer is not None:
            renderer.close()

    def observe(self, idx: np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(self.cfg.n_envs) if idx is None else idx
        beams = policy_beams(self.scans[idx], self.spec.lidar)
        goal = polar(self.poses[idx], self.goals[idx])
        extra = self.perception(self.world_of[idx], self.poses[idx], self.scans[idx])
        return np.concatenate([beams, goal, extra], axis=1).astype(np.float32)

    def reset(self, seed: int | None = None, tasks: list[Task] | None = None) -> np.ndarray:
        """Start every slot; with ``tasks`` (evaluation), slots take tasks from the list in order
        and the env reports ``info["exhausted"]`` once it runs dry."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.tasks = list(tasks) if tasks is not None else None
        self.alive[:] = True
        for k in range(self.cfg.n_envs):
            if self.tasks is not None and not self.tasks:
                self.alive[k:] = False
                break
            self._begin(k, self._next_task(k))
        return self.observe()

    # ---------------------------------------------------------------------------------- steps
    def _move(self, idx: np.ndarray, wheels: np.ndarray) -> np.ndarray:
        """Advance ``idx`` robots one control period; returns their collision flags."""
        dt = self.spec.control.ll_period_s
        before = self.poses[idx, :2].copy()
        # Kinematics do not depend on the world; lidar and contact run for every robot in its
        # own world in one call each (sim_bridge.grid.multi_grid).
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

    def _subgoals(
        self,
        active: np.ndarray,
        is_grid: np.ndarray,
        subgoal_xy: np.ndarray,
        rotations: dict[int, RotationTask],
        outcome: np.ndarray,
    ) -> None:
        """Run every ``active`` robot's subgoal to its end, tick by tick; each one's end into
        ``outcome``. The reference loop: :meth:`_subgoals_compiled` runs the same compiled."""
        cfg, spec = self.cfg, self.spec
        dt = spec.control.ll_period_s
        ticks = 0  # control periods this decision has run (every robot started together)
        # Each robot runs until navigation's rules end its subgoal (as on the runtime); the
        # subgoal timeout T ends every one at the latest.
        while len(idx := np.flatnonzero(active)):
            wheels = np.zeros((len(idx), 2))
            grid_rows = np.flatnonzero(is_grid[idx])
            if len(grid_rows):
                g = idx[grid_rows]
                obs = ll_observation_rows(self.scans, self.poses, subgoal_xy, self.wheels, g, spec)
                wheels[grid_rows] = np.clip(self.ll_policy(obs), -1, 1) * spec.robot.max_wheel_speed
            for r in np.flatnonzero(~is_grid[idx]):
                k = idx[r]
                cmd, done = rotations[k].command(self.poses[k, 2])
                if done:  # turned: ends before moving, at the pose the next decision sees
                    end = subgoal_end(
                        rotation=True,
                        distance=math.nan,
                        turned=True,
                        elapsed_s=ticks * dt,
                        spec=spec,
                    )
                    outcome[k], active[k] = end, False
                wheels[r] = cmd
            idx_move = idx[active[idx]]
            wheels = wheels[active[idx]]
            if not len(idx_move):
                break
            collided = self._move(idx_move, wheels)
            ticks += 1
            for k in idx_move:
                self.trajectories[k].append((self.poses[k, 0], self.poses[k, 1]))
            d_goal = np.hypot(*(self.goals[idx_move] - self.poses[idx_move, :2]).T)
            d_sub = np.hypot(*(subgoal_xy[idx_move] - self.poses[idx_move, :2]).T)
            for j, k in enumerate(idx_move):
                end = goal_end(float(d_goal[j]), bool(collided[j]), spec) or subgoal_end(
                    rotation=not is_grid[k],
                    distance=float(d_sub[j]),
                    turned=False,
                    elapsed_s=ticks * dt,
                    spec=spec,
                    episode_over=time_up(float(self.time[k]), cfg.episode_time_s),
                )
                if end is not None:
                    outcome[k], active[k] = end, False

    def _subgoals_compiled(
        self,
        active: np.ndarray,
        is_grid: np.ndarray,
        subgoal_xy: np.ndarray,
        rotations: dict[int, RotationTask],
        outcome: np.ndarray,
    ) -> None:
        """:meth:`_subgoals` in one numba call (training.envs.hl_rollout), for a CompiledMLP LL."""
        n, spec = self.cfg.n_envs, self.spec
        rot_remaining, rot_last_yaw = np.zeros(n), np.zeros(n)
        for k, task in rotations.items():
            rot_remaining[k], rot_last_yaw[k] = float(task.relative), float(self.poses[k, 2])
        # Every subgoal ends by its timeout T at the latest (the kernel checks the bound).
        ticks = math.ceil(spec.control.subgoal_timeout_s / spec.control.ll_period_s) + 2
        trajectory = np.empty((ticks, n, 2))
        steps = np.zeros(n, dtype=np.int64)
        codes = np.full(n, -1, dtype=np.int64)
        a, g, mlp = self.actuation, self.grids, self.ll_policy
        run_subgoals(
            active, is_grid, np.ascontiguousarray(subgoal_xy), rot_remaining, rot_last_yaw,
            self.goals, self.poses, self.scans, self.wheels, self.time, self.path,
            (a.velocity, a.actual, a.previous, a.accel, a.gain, a.delay), a.cfg.substeps,
            a.cfg.ideal, mlp.weights, mlp.biases, mlp.tanh_out, self.world_of, g.kernel_arrays(),
            self._lidar_table, self._robot_table, self._rules_table, trajectory, steps, codes,
        )  # fmt: skip
        for k in np.flatnonzero(codes >= 0):
            outcome[k] = END_NAMES[codes[k]]
            self.trajectories[k].extend(map(tuple, trajectory[: steps[k], k].tolist()))

    def step(self, actions: np.ndarray):
        cfg, spec = self.cfg, self.spec
        n = cfg.n_envs
        actions = np.asarray(actions, dtype=np.int64)
        d_before = np.hypot(*(self.goals - self.poses[:, :2]).T)
        is_grid = actions < spec.subgoals.n_grid
        subgoal_xy = np.zeros((n, 2))
        rotations = {}
        for k in range(n):  # (navigation.decode_action: the runtime's decoding too)
            target = decode_action(int(actions[k]), self.poses[k], spec)
            if target.rotation is None:
                subgoal_xy[k] = target.xy
                self.subgoal_log[k].append(tuple(subgoal_xy[k]))
            else:
                rotations[k] = target.rotation
        outcome = np.array([""] * n, dtype=object)
        active = self.alive.copy()
        if isinstance(self.ll_policy, CompiledMLP):
            self._subgoals_compiled(active, is_grid, subgoal_xy, rotations, outcome)
        else:
            self._subgoals(active, is_grid, subgoal_xy, rotations, outcome)
        outcome[~self.alive] = SubgoalEnd.IDLE
        for k in np.flatnonzero(self.alive):
            self.action_log[k].append(int(actions[k]))
            self.end_log[k].append(str(outcome[k]))
            self.last_action[k] = actions[k]

        d_after = np.hypot(*(self.goals - self.poses[:, :2]).T)
        reward = np.where(is_grid, d_before - d_after, 0.0)
        rot_k = np.where(is_grid, 0, actions - spec.subgoals.n_grid) // 2 + 1  # k of +-k pi/7
        reward = np.where(~is_grid, -cfg.c_r * rot_k, reward)
        reward = np.where(outcome == SubgoalEnd.TIMED_OUT, cfg.r_overtime, reward)
        reward = np.where(outcome == "collision", cfg.r_collision, reward)
        reward = np.where(outcome == "arrived", cfg.r_arrive, reward)
        # An episode that hits its time limit mid-subgoal ends too (truncated, not terminal).
        over_time = (
            (self.time >= cfg.episode_time_s - TIME_EPS_S)
            & (outcome != "arrived")
            & (outcome != "collision")
        )
        terminated = ((outcome == "arrived") | (outcome == "collision")) & self.alive
        truncated = over_time & ~terminated & self.alive
        obs = self.observe()
        done = np.flatnonzero(terminated | truncated)
        episode_outcome = np.where(
            outcome == "collision",
            "collision",
            np.where(outcome == "arrived", "arrived", "timeout"),
        )
        info: dict[str, Any] = {"outcome": episode_outcome, "step_outcome": outcome}
        if len(done):
            info["done_idx"] = done
            info["final_obs"] = obs[done].copy()
            info["episodes"] = [self._episode_record(k, episode_outcome[k]) for k in done]
            restarted = []
            for k in done:
                if self.tasks is not None and not self.tasks:
                    self.alive[k] = False
                    continue
                self._begin(k, self._next_task(k))
                restarted.append(k)
            if restarted:
                obs[restarted] = self.observe(np.asarray(restarted))
            info["exhausted"] = self.tasks is not None and not self.tasks
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _episode_record(self, k: int, outcome: str) -> dict[str, Any]:
        return {
            "world": int(self.world_of[k]),
            "outcome": str(outcome),
            "time_s": float(self.time[k]),
            "path_length_m": float(self.path[k]),
            "geodesic_m": float(self.geodesic[k]),
            "goal": tuple(self.goals[k]),
            "trajectory": list(self.trajectories[k]),
            "subgoals": list(self.subgoal_log[k]),
            **behaviour_counts(self.action_log[k], self.end_log[k], self.spec),
        }

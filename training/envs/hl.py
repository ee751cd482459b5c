"""High-level navigation task (paper III-B): pick one of 23 subgoals per decision.

A grid action (0..8) hands the subgoal to the frozen LL policy, which drives until the subgoal
is reached, the robot collides, or the subgoal timeout T passes; a rotation action (9..22)
turns in place with the deterministic controller the runtime also uses. Reward eq. 6:
``r_arrive`` at the final target, ``r_collision`` on contact (episode ends), ``r_overtime`` when
the LL misses T, else the approach ``d_{t-1} - d_t`` to the final target for grid actions and
``-c_r |7 theta / pi|`` for rotations. State ``[beams || goal polar || perception]``.

One ``step`` is one decision for every robot. Robots execute their subgoals in lockstep on the
grid backend; a robot that finishes early waits for the others (simple, and the waste is
bounded by T). Every method gets the same episode limit in simulated seconds. The world
slots, the start-goal episodes, their records and the step contract are
:class:`training.envs.base.GoalVecEnv`'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pew_runtime.contract.controllers import RotationTask
from pew_runtime.contract.navigation import (
    TIME_EPS_S,
    SubgoalEnd,
    decode_action,
    goal_end,
    subgoal_end,
    time_up,
)
from pew_runtime.contract.observation import polar, policy_beams
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import ActuationConfig
from training.envs.base import ActResult, GoalVecEnv, Task
from training.envs.episodes import behaviour_counts
from training.envs.fast_obs import ll_observation_rows
from training.envs.hl_rollout import (
    END_NAMES,
    ActuationState,
    Body,
    Grid,
    Lidar,
    LLNet,
    Robots,
    Rules,
    Subgoals,
    Trace,
    run_subgoals,
)
from training.envs.perception import NoPerception, Perception
from training.nets.fast_policy import CompiledMLP
from training.worlds.nav_worlds import NavWorld, policy_world_seeds
from training.worlds.slots import WorldSlots
from training.worlds.stream import WorldStream

LLPolicy = Callable[[np.ndarray], np.ndarray]  # LL observations (n, 44) -> actions in [-1, 1]


@dataclass
class HLEnvConfig:
    n_envs: int = 16
    # The fixed worlds of an env given neither worlds nor slots (training.envs.base.SlotVecEnv)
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


class HLVecEnv(GoalVecEnv):
    def __init__(
        self,
        cfg: HLEnvConfig,
        ll_policy: LLPolicy,
        perception: Perception | None = None,
        spec: Spec = DEFAULT_SPEC,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
        slots: WorldSlots | None = None,
    ) -> None:
        """The worlds: ``slots``, or ``worlds`` and ``stream`` (see
        :class:`training.envs.base.SlotVecEnv`)."""
        super().__init__(cfg, spec, seed, worlds, stream, slots)
        self.ll_policy = ll_policy
        self.perception = perception or NoPerception()
        set_world = getattr(self.perception, "set_world", None)
        if set_world is not None:
            self.slots.on_swap.append(set_world)
        n = cfg.n_envs
        # What training.envs.hl_rollout.run_subgoals reads that a decision does not change.
        lidar, robot, control = spec.lidar, spec.robot, spec.control
        self.kernel_lidar = Lidar(
            group=lidar.beams // lidar.policy_beams,
            range_min=lidar.range_min,
            range_max=lidar.range_max,
            angle_min=lidar.angle_min,
            increment=lidar.angle_increment,
            beam_cos=np.cos(self.grids.beam_angles),  # as the backends compute their beams'
            beam_sin=np.sin(self.grids.beam_angles),
        )
        self.kernel_body = Body(
            wheel_radius=robot.wheel_radius,
            wheel_separation=robot.wheel_separation,
            max_wheel_speed=robot.max_wheel_speed,
            max_angular_speed=robot.max_angular_speed,
            collision_radius=robot.body_radius + cfg.collision_margin_m,  # as MultiGrid adds it
        )
        self.kernel_rules = Rules(
            goal_radius=control.goal_radius,
            subgoal_radius=control.subgoal_radius,
            subgoal_timeout_s=control.subgoal_timeout_s,
            rotation_tolerance_rad=control.rotation_tolerance_rad,
            period_s=control.ll_period_s,
            episode_time_s=cfg.episode_time_s,
        )
        self.n_actions = spec.subgoals.n_actions
        self.obs_dim = spec.lidar.policy_beams + 2 + self.perception.dim
        # Each slot's previous HL action in this episode, -1 before the first (for
        # navigation.turn_back_mask).
        self.last_action = np.full(n, -1, dtype=np.int64)
        self.subgoal_log: list[list[tuple[float, float]]] = [[] for _ in range(n)]
        # Per slot, this episode's HL actions and how each subgoal ended: the behaviour counts
        # of the evaluation records (training.envs.episodes.behaviour_counts).
        self.action_log: list[list[int]] = [[] for _ in range(n)]
        self.end_log: list[list[str]] = [[] for _ in range(n)]

    # ------------------------------------------------------------------------------- episodes
    def _begin(self, k: int, task: Task) -> None:
        super()._begin(k, task)
        self.last_action[k] = -1
        self.subgoal_log[k] = []
        self.action_log[k] = []
        self.end_log[k] = []

    def close(self) -> None:
        """Stop the world stream and the renderer's pybullet scenes."""
        super().close()
        renderer = getattr(self.perception, "renderer", None)
        if renderer is not None:
            renderer.close()

    def observe(self, idx: np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(self.cfg.n_envs) if idx is None else idx
        beams = policy_beams(self.scans[idx], self.spec.lidar)
        goal = polar(self.poses[idx], self.goals[idx])
        extra = self.perception(self.world_of[idx], self.poses[idx], self.scans[idx])
        return np.concatenate([beams, goal, extra], axis=1).astype(np.float32)

    # ---------------------------------------------------------------------------------- steps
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
            self._trace(idx_move)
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
        a, mlp = self.actuation, self.ll_policy
        run_subgoals(
            Subgoals(
                active=active,
                is_grid=is_grid,
                xy=np.ascontiguousarray(subgoal_xy),
                rot_remaining=rot_remaining,
                rot_last_yaw=rot_last_yaw,
            ),
            Robots(
                goals=self.goals,
                poses=self.poses,
                scans=self.scans,
                wheels=self.wheels,
                time=self.time,
                path=self.path,
                world_of=self.world_of,
            ),
            ActuationState(
                velocity=a.velocity,
                actual=a.actual,
                previous=a.previous,
                accel=a.accel,
                gain=a.gain,
                delay=a.delay,
                substeps=a.cfg.substeps,
                ideal=a.cfg.ideal,
            ),
            LLNet(weights=mlp.weights, biases=mlp.biases, tanh_out=mlp.tanh_out),
            Grid(*self.grids.kernel_arrays()),
            self.kernel_lidar,
            self.kernel_body,
            self.kernel_rules,
            Trace(trajectory=trajectory, steps=steps, outcome=codes),
        )
        for k in np.flatnonzero(codes >= 0):
            outcome[k] = END_NAMES[codes[k]]
            self.trajectories[k].extend(map(tuple, trajectory[: steps[k], k].tolist()))

    def _act(self, actions: np.ndarray) -> ActResult:
        """One decision for every robot: each runs its subgoal to its end."""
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
        episode_outcome = np.where(
            outcome == "collision",
            "collision",
            np.where(outcome == "arrived", "arrived", "timeout"),
        )
        info: dict[str, Any] = {"outcome": episode_outcome, "step_outcome": outcome}
        return reward, terminated, truncated, info

    def _episode_record(self, k: int, outcome: str) -> dict[str, Any]:
        return {
            **super()._episode_record(k, outcome),
            "subgoals": list(self.subgoal_log[k]),
            **behaviour_counts(self.action_log[k], self.end_log[k], self.spec),
        }

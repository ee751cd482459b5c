"""Flat (non-hierarchical) navigation to the final target, for the paper's two baselines (IV-C).

* ``continuous`` (Tai et al. 2017, ``ddpg-flat``): lidar + target polar + previous wheel speeds
  -> two wheel speeds, the same network and state layout as the LL policy;
* ``discrete`` (Marchesini & Farinelli 2020, ``ddqn-discrete``): lidar + target polar -> one of
  5 actions, as the paper adapted them: forward, or turn in place at two rates either way.

Both use the reward shape of eq. 7 toward the final target (arrive / collide / approach) and the
same start-goal distances and episode limit in simulated seconds as the HL methods.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pew_runtime.contract.controllers import body_to_wheels
from pew_runtime.contract.observation import polar, policy_beams
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import Actuation, ActuationConfig
from sim_bridge.grid.multi_grid import MultiGrid
from sim_bridge.worlds.reachability import sample_start_goal
from training.envs.fast_obs import ll_observation_rows
from training.envs.hl import TIME_EPS_S, Task
from training.worlds.nav_worlds import NavWorld, load_nav_worlds, policy_world_seeds
from training.worlds.slots import WorldSlots
from training.worlds.stream import WorldStream

DISCRETE_ACTIONS = ("forward", "left-slow", "right-slow", "left-fast", "right-fast")

# ``--reward`` names -> FlatEnvConfig fields: eq. 7's arrival and collision rewards, the factor
# on each step's progress toward the target (metres), and a per-step time cost.
REWARD_KEYS = {
    "arrive": "r_arrive",
    "collision": "r_collision",
    "progress": "c_d",
    "step": "r_step",
}


def parse_reward(text: str) -> dict[str, float]:
    """``"arrive=100,collision=-100"`` -> FlatEnvConfig overrides (``{"r_arrive": 100.0, ...}``);
    keys left out keep the preset's. Refuses unknown keys, non-numbers and signs that would
    reward a collision or time, or punish arriving or progress."""
    out: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or key not in REWARD_KEYS:
            raise ValueError(
                f"reward term {part!r}: write KEY=VALUE with KEY one of {', '.join(REWARD_KEYS)}"
            )
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"reward term {part!r}: {value.strip()!r} is not a number") from None
        if not np.isfinite(number):
            raise ValueError(f"reward term {part!r}: must be finite")
        out[REWARD_KEYS[key]] = number
    if not out:
        raise ValueError(
            f"empty reward: give at least one of {', '.join(k + '=' for k in REWARD_KEYS)}"
        )
    if (
        out.get("r_arrive", 1.0) <= 0
        or out.get("c_d", 0.0) < 0
        or out.get("r_collision", 0.0) > 0
        or out.get("r_step", 0.0) > 0
    ):
        raise ValueError(
            f"reward {text!r}: arrive must be > 0, progress >= 0, collision <= 0 and step <= 0"
        )
    return out


def discrete_wheels(actions: np.ndarray, spec: Spec) -> np.ndarray:
    """(n,) action indices -> (n, 2) wheel speeds: forward at full speed, turns at 1/4 and 1/2
    of the top in-place rate."""
    w_top = spec.robot.max_angular_speed
    v = np.where(np.asarray(actions) == 0, spec.robot.max_linear_speed, 0.0)
    w = np.select(
        [actions == 1, actions == 2, actions == 3, actions == 4],
        [0.25 * w_top, -0.25 * w_top, 0.5 * w_top, -0.5 * w_top],
        0.0,
    )
    return body_to_wheels(v, w, spec)


@dataclass
class FlatEnvConfig:
    n_envs: int = 16
    world_seeds: tuple[int, ...] = field(default_factory=lambda: policy_world_seeds(10))
    action_mode: str = "continuous"  # or "discrete"
    distance_band: tuple[float, float] = (2.0, 10.0)
    episode_time_s: float = 120.0
    r_arrive: float = 20.0
    r_collision: float = -3.0
    c_d: float = 10.0
    # Added to every step that neither arrives nor collides: a cost of time (not in eq. 7;
    # 0 is the paper's reward). A policy that only turns in place then loses reward.
    r_step: float = 0.0
    sequence_episodes: int = 0  # > 0: the fixed worlds in turn (training.worlds.slots)
    # How wheel commands become motion (sim_bridge.grid.actuation); the default is the ideal robot.
    actuation: ActuationConfig = field(default_factory=ActuationConfig)
    # > 0: also a collision this near an occupied cell (as HLEnvConfig.collision_margin_m)
    collision_margin_m: float = 0.0
    geodesics: bool = True  # each task's geodesic for SPL (as HLEnvConfig.geodesics)


class FlatNavVecEnv:
    def __init__(
        self,
        cfg: FlatEnvConfig,
        spec: Spec = DEFAULT_SPEC,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
    ) -> None:
        if cfg.action_mode not in ("continuous", "discrete"):
            raise ValueError(f"action_mode must be continuous or discrete, got {cfg.action_mode!r}")
        self.cfg, self.spec = cfg, spec
        worlds = worlds if worlds is not None else load_nav_worlds(cfg.world_seeds, spec)
        self.slots = WorldSlots(worlds, cfg.n_envs, spec, stream, cfg.sequence_episodes)
        self.worlds, self.maps = self.slots.worlds, self.slots.maps  # change in place on swaps
        self.grids = MultiGrid([w.backend for w in self.worlds])
        self.slots.on_swap.append(lambda i, nav: self.grids.set(i, nav.backend))
        self.rng = np.random.default_rng(seed)
        n = cfg.n_envs
        self.discrete = cfg.action_mode == "discrete"
        self.n_actions = len(DISCRETE_ACTIONS)
        self.obs_dim = spec.lidar.policy_beams + 2 + (0 if self.discrete else 2)
        self.world_of = self.slots.world_of
        self.poses, self.goals = np.zeros((n, 3)), np.zeros((n, 2))
        self.wheels = np.zeros((n, 2))  # actual wheel speeds, as odometry reports them
        # Its own generator: the ideal robot draws nothing, so old runs replay exactly.
        self.actuation = Actuation(cfg.actuation, n, spec, np.random.default_rng([seed, 1]))
        self.scans = np.zeros((n, spec.lidar.beams), dtype=np.float32)
        self.time, self.path, self.geodesic = np.zeros(n), np.zeros(n), np.zeros(n)
        self.dist = np.zeros(n)
        self.tasks: list[Task] | None = None
        self.alive = np.ones(n, dtype=bool)
        self.trajectories: list[list[tuple[float, float]]] = [[] for _ in range(n)]

    def _begin(self, k: int) -> None:
        if self.tasks is not None:
            task = self.tasks.pop(0)
        else:
            w = self.slots.next_episode(k)
            band, geodesic = self.cfg.distance_band, self.cfg.geodesics
            pair = sample_start_goal(self.maps[w], self.rng, band, n=1, geodesic=geodesic)[0]
            task = Task(w, (*pair.start, pair.yaw), pair.goal, pair.geodesic)
        self.world_of[k] = task.world
        self.poses[k], self.goals[k], self.geodesic[k] = task.start, task.goal, task.geodesic
        self.wheels[k] = 0.0
        self.actuation.reset(np.array([k]))
        self.time[k] = self.path[k] = 0.0
        self.scans[k] = self.worlds[task.world].backend.cast(self.poses[k])
        self.dist[k] = np.hypot(*(self.goals[k] - self.poses[k, :2]))
        self.trajectories[k] = [tuple(task.start[:2])]

    @property
    def worlds_seen(self) -> set[str]:
        return self.slots.seen

    def close(self) -> None:
        if self.slots.stream is not None:
            self.slots.stream.close()

    def observe(self, idx: np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(self.cfg.n_envs) if idx is None else idx
        if self.discrete:
            beams = policy_beams(self.scans[idx], self.spec.lidar)
            goal = polar(self.poses[idx], self.goals[idx])
            return np.concatenate([beams, goal], axis=1).astype(np.float32)
        return ll_observation_rows(self.scans, self.poses, self.goals, self.wheels, idx, self.spec)

    def reset(self, seed: int | None = None, tasks: list[Task] | None = None) -> np.ndarray:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.tasks = list(tasks) if tasks is not None else None
        self.alive[:] = True
        for k in range(self.cfg.n_envs):
            if self.tasks is not None and not self.tasks:
                self.alive[k:] = False
                break
            self._begin(k)
        return self.observe()

    def step(self, actions: np.ndarray):
        cfg, spec = self.cfg, self.spec
        if self.discrete:
            wheels = discrete_wheels(np.asarray(actions, dtype=np.int64), spec)
        else:
            wheels = np.clip(actions, -1.0, 1.0) * spec.robot.max_wheel_speed
        wheels = np.where(self.alive[:, None], wheels, 0.0)
        collided = np.zeros(cfg.n_envs, dtype=bool)
        sel = np.flatnonzero(self.alive)
        if len(sel):  # every robot in its own world, one kernel call each (multi_grid)
            before = self.poses[sel, :2].copy()
            self.poses[sel] = self.actuation.move(
                self.worlds[0].backend, self.poses[sel], wheels[sel], sel, spec.control.ll_period_s
            )
            where = self.world_of[sel]
            self.scans[sel] = self.grids.cast(where, self.poses[sel])
            collided[sel] = self.grids.collides(
                where, self.poses[sel, :2], margin=self.cfg.collision_margin_m
            )
            self.path[sel] += np.hypot(*(self.poses[sel, :2] - before).T)
            for k in sel:
                self.trajectories[k].append((self.poses[k, 0], self.poses[k, 1]))
        self.wheels = np.where(self.alive[:, None], self.actuation.actual, 0.0)
        self.time[self.alive] += spec.control.ll_period_s
        new_dist = np.hypot(*(self.goals - self.poses[:, :2]).T)
        arrived = (new_dist <= spec.control.goal_radius) & ~collided & self.alive
        reward = cfg.c_d * (self.dist - new_dist) + cfg.r_step
        reward = np.where(arrived, cfg.r_arrive, np.where(collided, cfg.r_collision, reward))
        self.dist = new_dist
        terminated = (arrived | collided) & self.alive
        truncated = (self.time >= cfg.episode_time_s - TIME_EPS_S) & ~terminated & self.alive
        outcome = np.where(collided, "collision", np.where(arrived, "arrived", "timeout"))
        obs = self.observe()
        info: dict[str, Any] = {"outcome": outcome, "arrived": arrived, "collided": collided}
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            info["done_idx"], info["final_obs"] = done, obs[done].copy()
            info["episodes"] = [
                {
                    "world": int(self.world_of[k]),
                    "outcome": str(outcome[k]),
                    "time_s": float(self.time[k]),
                    "path_length_m": float(self.path[k]),
                    "geodesic_m": float(self.geodesic[k]),
                    "goal": tuple(self.goals[k]),
                    "trajectory": list(self.trajectories[k]),
                    "subgoals": [],
                }
                for k in done
            ]
            restarted = []
            for k in done:
                if self.tasks is not None and not self.tasks:
                    self.alive[k] = False
                    continue
                self._begin(k)
                restarted.append(k)
            if restarted:
                obs[restarted] = self.observe(np.asarray(restarted))
            info["exhausted"] = self.tasks is not None and not self.tasks
        return obs, reward.astype(np.float32), terminated, truncated, info

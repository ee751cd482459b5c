"""Flat (non-hierarchical) navigation to the final target, for the paper's two baselines (IV-C).

* ``continuous`` (Tai et al. 2017, ``ddpg-flat``): lidar + target polar + previous wheel speeds
  -> two wheel speeds, the same network and state layout as the LL policy;
* ``discrete`` (Marchesini & Farinelli 2020, ``ddqn-discrete``): lidar + target polar -> one of
  5 actions, as the paper adapted them: forward, or turn in place at two rates either way.

Both use the reward shape of eq. 7 toward the final target (arrive / collide / approach) and the
same start-goal distances and episode limit in simulated seconds as the HL methods: the world
slots, the start-goal episodes, their records and the step contract are
:class:`training.envs.base.GoalVecEnv`'s, as the HL env's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pew_runtime.contract.controllers import body_to_wheels
from pew_runtime.contract.navigation import TIME_EPS_S
from pew_runtime.contract.observation import polar, policy_beams
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import ActuationConfig
from training.envs.base import ActResult, GoalVecEnv, Task
from training.envs.fast_obs import ll_observation_rows
from training.worlds.nav_worlds import NavWorld, policy_world_seeds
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


class FlatNavVecEnv(GoalVecEnv):
    def __init__(
        self,
        cfg: FlatEnvConfig,
        spec: Spec = DEFAULT_SPEC,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
        slots: WorldSlots | None = None,
    ) -> None:
        """The worlds: ``slots``, or ``worlds`` and ``stream`` (see
        :class:`training.envs.base.SlotVecEnv`)."""
        if cfg.action_mode not in ("continuous", "discrete"):
            raise ValueError(f"action_mode must be continuous or discrete, got {cfg.action_mode!r}")
        super().__init__(cfg, spec, seed, worlds, stream, slots)
        self.discrete = cfg.action_mode == "discrete"
        self.n_actions = len(DISCRETE_ACTIONS)
        self.obs_dim = spec.lidar.policy_beams + 2 + (0 if self.discrete else 2)
        self.dist = np.zeros(cfg.n_envs)  # to the goal, after the last step

    def _begin(self, k: int, task: Task) -> None:
        super()._begin(k, task)
        self.dist[k] = np.hypot(*(self.goals[k] - self.poses[k, :2]))

    def observe(self, idx: np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(self.cfg.n_envs) if idx is None else idx
        if self.discrete:
            beams = policy_beams(self.scans[idx], self.spec.lidar)
            goal = polar(self.poses[idx], self.goals[idx])
            return np.concatenate([beams, goal], axis=1).astype(np.float32)
        return ll_observation_rows(self.scans, self.poses, self.goals, self.wheels, idx, self.spec)

    def _act(self, actions: np.ndarray) -> ActResult:
        """One control period of wheel commands (continuous) or of a discrete action."""
        cfg, spec = self.cfg, self.spec
        if self.discrete:
            wheels = discrete_wheels(np.asarray(actions, dtype=np.int64), spec)
        else:
            wheels = np.clip(actions, -1.0, 1.0) * spec.robot.max_wheel_speed
        collided = np.zeros(cfg.n_envs, dtype=bool)
        sel = np.flatnonzero(self.alive)
        if len(sel):
            collided[sel] = self._move(sel, wheels[sel])
            self._trace(sel)
        self.wheels[~self.alive] = 0.0  # an idle slot's robot observes standing wheels
        new_dist = np.hypot(*(self.goals - self.poses[:, :2]).T)
        arrived = (new_dist <= spec.control.goal_radius) & ~collided & self.alive
        reward = cfg.c_d * (self.dist - new_dist) + cfg.r_step
        reward = np.where(arrived, cfg.r_arrive, np.where(collided, cfg.r_collision, reward))
        self.dist = new_dist
        terminated = (arrived | collided) & self.alive
        truncated = (self.time >= cfg.episode_time_s - TIME_EPS_S) & ~terminated & self.alive
        outcome = np.where(collided, "collision", np.where(arrived, "arrived", "timeout"))
        info: dict[str, Any] = {"outcome": outcome, "arrived": arrived, "collided": collided}
        return reward, terminated, truncated, info

    def _episode_record(self, k: int, outcome: str) -> dict[str, Any]:
        return {**super()._episode_record(k, outcome), "subgoals": []}

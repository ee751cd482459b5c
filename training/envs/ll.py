"""Low-level navigation task (paper III-C): reach a nearby subgoal with wheel-speed commands.

State ``[policy beams || subgoal polar || wheel speeds]`` (``pew_runtime.contract.observation``),
action two
wheel speeds in [-1, 1] scaled by the spec's ``max_wheel_speed``, reward eq. 7:
``r_arrive`` within ``subgoal_radius``, ``r_collision`` on contact, else ``c_d (d_{t-1} - d_t)``.
Subgoals are drawn as in IV-A: free, at least 0.5 m away, within a 4 m square around the robot.

Under an HL the robot reaches each subgoal moving and gets the next one where it stands; an LL
episode starts from rest at a random pose. ``chain_prob`` > 0 makes an arrival start the next
episode where the last one ended, wheels turning, with a new subgoal around it (drawn from a
random stream of its own, so ``chain_prob`` 0 leaves every other draw as it is).

:class:`LLVecEnv` steps many robots at once on the grid backend (that is what makes RL on two
cores feasible) and resets finished ones in place (the world slots and the step contract are
:class:`training.envs.base.SlotVecEnv`'s; the subgoal episodes are its own); :class:`LLEnv`
is the single-robot Gymnasium view of the same code, for ``check_env`` and for users.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.grid.actuation import ActuationConfig
from training.envs.base import ActResult, SlotVecEnv
from training.envs.fast_obs import ll_observation_rows
from training.worlds.nav_worlds import NavWorld, policy_world_seeds
from training.worlds.slots import WorldSlots
from training.worlds.stream import WorldStream


@dataclass
class LLEnvConfig:
    n_envs: int = 16
    world_seeds: tuple[int, ...] = field(default_factory=lambda: policy_world_seeds(10))
    max_steps: int = 100  # 10 s at 10 Hz: enough for a 2.8 m subgoal at half speed
    r_arrive: float = 20.0
    r_collision: float = -3.0
    c_d: float = 10.0
    subgoal_min_m: float = 0.5
    subgoal_half_square_m: float = 2.0  # the 4 m square of IV-A
    clearance_m: float = 0.05
    sequence_episodes: int = 0  # > 0: the fixed worlds in turn (training.worlds.slots)
    # Probability that an arrival chains: the next episode keeps the pose and wheel speeds.
    chain_prob: float = 0.0
    # How wheel commands become motion (sim_bridge.grid.actuation); the default is the ideal robot.
    actuation: ActuationConfig = field(default_factory=ActuationConfig)
    # > 0: also a collision this near an occupied cell (as HLEnvConfig.collision_margin_m)
    collision_margin_m: float = 0.0


class LLVecEnv(SlotVecEnv):
    """``n_envs`` robots spread over the worlds; ``step`` auto-resets finished robots and returns
    the terminal observation in ``info["final_obs"]`` for them (training.envs.base)."""

    # The LL samples poses from the grid, not start-goal pairs: no WorldMap needed.
    needs_maps = False

    def __init__(
        self,
        cfg: LLEnvConfig,
        spec: Spec = DEFAULT_SPEC,
        seed: int = 0,
        worlds: list[NavWorld] | None = None,
        stream: WorldStream | None = None,
        slots: WorldSlots | None = None,
    ) -> None:
        """The worlds: ``slots``, or ``worlds`` and ``stream`` (see
        :class:`training.envs.base.SlotVecEnv`)."""
        if not 0.0 <= cfg.chain_prob <= 1.0:
            raise ValueError(f"chain_prob must be in [0, 1], got {cfg.chain_prob}")
        super().__init__(cfg, spec, seed, worlds, stream, slots)
        self.chain_rng = np.random.default_rng([seed, 2])
        self.steps = np.zeros(cfg.n_envs, dtype=np.int64)
        self.dist = np.zeros(cfg.n_envs)  # to the subgoal, after the last step
        self.obs_dim = spec.ll_obs_dim

    def _start(self, idx: np.ndarray, chained: np.ndarray | None = None) -> np.ndarray:
        """New episodes in slots ``idx``; where ``chained`` (a mask over ``idx``) holds and the
        slot stays in its world, the robot keeps its pose and wheel speeds."""
        keep = np.zeros(len(idx), dtype=bool) if chained is None else chained.copy()
        for j, k in enumerate(idx):  # one LL episode is one subgoal: worlds move on per episode
            before = self.worlds[self.world_of[k]]
            w = self.slots.next_episode(int(k))
            keep[j] &= self.worlds[w] is before  # a new home: start afresh
        for w, nav in enumerate(self.worlds):
            in_w = self.world_of[idx] == w
            fresh, moving = idx[in_w & ~keep], idx[in_w & keep]
            if len(fresh):
                self.poses[fresh] = nav.sample_free_poses(
                    self.rng, len(fresh), self.cfg.clearance_m
                )
            # One draw for both, fresh first: without chaining, the draws of unchained runs.
            sel = np.concatenate([fresh, moving])
            if not len(sel):
                continue
            self.goals[sel] = nav.sample_near(
                self.rng,
                self.poses[sel, :2],
                self.cfg.subgoal_min_m,
                self.cfg.subgoal_half_square_m,
                self.cfg.clearance_m,
            )
        self._stop(idx[~keep])
        self.steps[idx] = 0
        self.time[idx] = 0.0
        self.path[idx] = 0.0
        self._scan(idx)
        self.dist[idx] = np.hypot(*(self.goals[idx] - self.poses[idx, :2]).T)
        return idx

    def _end_episodes(self, done: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        chained = None
        if self.cfg.chain_prob > 0.0:
            draw = self.chain_rng.random(len(done)) < self.cfg.chain_prob
            chained = info["arrived"][done] & draw
        info["chained"] = np.zeros(len(done), dtype=bool) if chained is None else chained
        return self._start(done, chained)

    def observe(self, idx: np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(self.cfg.n_envs) if idx is None else idx
        return ll_observation_rows(self.scans, self.poses, self.goals, self.wheels, idx, self.spec)

    def _act(self, actions: np.ndarray) -> ActResult:
        """Actions (N, 2) in [-1, 1]: one control period of wheel speeds for every robot."""
        cfg, spec = self.cfg, self.spec
        commands = np.clip(actions, -1.0, 1.0) * spec.robot.max_wheel_speed
        collided = self._move(np.arange(cfg.n_envs), commands)
        self.steps += 1
        new_dist = np.hypot(*(self.goals - self.poses[:, :2]).T)
        arrived = (new_dist <= spec.control.subgoal_radius) & ~collided
        reward = cfg.c_d * (self.dist - new_dist)
        reward = np.where(arrived, cfg.r_arrive, reward)
        reward = np.where(collided, cfg.r_collision, reward)
        self.dist = new_dist
        terminated = arrived | collided
        truncated = (self.steps >= cfg.max_steps) & ~terminated
        info: dict[str, Any] = {"arrived": arrived, "collided": collided}
        return reward, terminated, truncated, info


def ll_observation_space(spec: Spec) -> gym.spaces.Box:
    low = np.concatenate(
        [np.zeros(spec.lidar.policy_beams), [0.0, -np.pi], np.full(2, -spec.robot.max_wheel_speed)]
    )
    high = np.concatenate(
        [np.ones(spec.lidar.policy_beams), [50.0, np.pi], np.full(2, spec.robot.max_wheel_speed)]
    )
    return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


class LLEnv(gym.Env):
    """Single-robot Gymnasium environment over :class:`LLVecEnv`'s dynamics."""

    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium's convention)

    def __init__(self, cfg: LLEnvConfig | None = None, spec: Spec = DEFAULT_SPEC) -> None:
        cfg = cfg or LLEnvConfig()
        self._vec = LLVecEnv(LLEnvConfig(**{**cfg.__dict__, "n_envs": 1}), spec)
        self.observation_space = ll_observation_space(spec)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # Draw the vec env's stream from the Gymnasium-owned np_random so seeding follows it.
        self._vec.rng = self.np_random
        obs = self._vec.reset()
        return obs[0], {}

    def step(self, action):
        obs, reward, term, trunc, info = self._vec.step(np.asarray(action, dtype=np.float64)[None])
        if "final_obs" in info:  # report the terminal observation, not the auto-reset one
            obs = info["final_obs"]
        out = {"arrived": bool(info["arrived"][0]), "collided": bool(info["collided"][0])}
        return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), out

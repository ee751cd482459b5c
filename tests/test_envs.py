import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pew_runtime.controllers import body_to_wheels
from pew_runtime.navigation import SubgoalEnd
from pew_runtime.spec import DEFAULT_SPEC
from sim_bridge.floorplan import Box, Room, World
from training.hl_env import HLEnvConfig, HLVecEnv, Task
from training.ll_env import LLEnv, LLEnvConfig, LLVecEnv
from training.nav_worlds import NavWorld
from training.perception import PewLabelPerception

SPEC = DEFAULT_SPEC


def open_room(width: float = 8.0, height: float = 6.0) -> World:
    t = 0.1
    walls = (
        Box(width / 2, t / 2, width / 2, t / 2),
        Box(width / 2, height - t / 2, width / 2, t / 2),
        Box(t / 2, height / 2, t / 2, height / 2),
        Box(width - t / 2, height / 2, t / 2, height / 2),
    )
    return World("open-room", None, (width, height), walls, (Room(t, t, width - t, height - t),))


def go_to(obs: np.ndarray, dist_col: int = 40) -> np.ndarray:
    """Scripted LL: turn toward the subgoal and drive; actions in [-1, 1]."""
    d, th = obs[:, dist_col], obs[:, dist_col + 1]
    v = np.clip(d, 0.0, 1.0) * 0.45 * np.clip(np.cos(th), 0.0, None)
    wheels = body_to_wheels(v, 2.5 * th, SPEC) / SPEC.robot.max_wheel_speed
    return np.clip(wheels, -1.0, 1.0)


@pytest.fixture(scope="module")
def room() -> list[NavWorld]:
    return [NavWorld(open_room(), SPEC)]


def test_ll_env_passes_gymnasium_checker():
    env = LLEnv(LLEnvConfig(world_seeds=(1100,)))
    check_env(env, skip_render_check=True)


def test_ll_env_seeded_determinism(room):
    cfg = LLEnvConfig(n_envs=4)
    a, b = LLVecEnv(cfg, worlds=room), LLVecEnv(cfg, worlds=room)
    np.testing.assert_array_equal(a.reset(seed=3), b.reset(seed=3))
    act = np.random.default_rng(0).uniform(-1, 1, (4, 2))
    np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])


def test_ll_rewards_approach_arrive_and_collide(room):
    env = LLVecEnv(LLEnvConfig(n_envs=1), worlds=room)
    env.reset(seed=0)
    env.poses[0] = (2.0, 3.0, 0.0)
    env.goals[0] = (3.0, 3.0)
    env.dist[:] = 1.0
    _, r, term, _, _ = env.step(np.array([[1.0, 1.0]]))
    # Full speed straight ahead for 0.1 s closes ~0.05 m: approach reward c_d * 0.05.
    assert r[0] == pytest.approx(10 * SPEC.robot.max_linear_speed * 0.1, rel=1e-3) and not term[0]
    arrived = False
    for _ in range(40):
        _, r, term, _, info = env.step(go_to(env.observe()))
        if term[0]:
            arrived = bool(info["arrived"][0])
            break
    assert arrived and r[0] == 20.0
    env.poses[0] = (0.30, 3.0, math.pi)  # facing the wall, 0.02 m from touching it
    _, r, term, _, info = env.step(np.array([[1.0, 1.0]]))
    assert term[0] and info["collided"][0] and r[0] == -3.0


def test_hl_env_rewards_and_arrival(room):
    env = HLVecEnv(HLEnvConfig(n_envs=1), go_to, PewLabelPerception(room, SPEC), worlds=room)
    obs = env.reset(tasks=[Task(0, (1.0, 3.0, 0.0), (3.4, 3.0))])
    assert obs.shape == (1, 40 + 2 + 45)
    # Rotation by +2 pi / 7 (action 9 + 2) costs c_r * 2 and turns the robot.
    _, r, term, _, info = env.step(np.array([11]))
    assert r[0] == pytest.approx(-0.05 * 2) and info["step_outcome"][0] == "rotated"
    assert env.poses[0, 2] == pytest.approx(2 * math.pi / 7, abs=0.06)
    env.step(np.array([12]))  # and back by -2 pi / 7
    # Grid subgoal straight ahead 1.5 m (action 7 = x 1.5, y 0): approach reward ~1.25 m.
    _, r, term, _, info = env.step(np.array([7]))
    assert info["step_outcome"][0] == "reached" and 1.0 < r[0] < 1.5
    for _ in range(5):
        _, r, term, _, info = env.step(np.array([7]))
        if term[0]:
            break
    assert term[0] and r[0] == 20.0
    record = info["episodes"][0]
    assert record["outcome"] == "arrived" and record["path_length_m"] > 2.0
    assert info["exhausted"]


def test_hl_env_overtime_when_subgoal_unreachable(room):
    def stand_still(obs: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), 2))

    env = HLVecEnv(HLEnvConfig(n_envs=1), stand_still, worlds=room)
    env.reset(tasks=[Task(0, (2.0, 3.0, 0.0), (6.0, 3.0))])
    _, r, term, trunc, info = env.step(np.array([4]))
    timed_out = info["step_outcome"][0] == SubgoalEnd.TIMED_OUT  # the HL env said "overtime"
    assert timed_out and r[0] == -3.0 and not (term[0] or trunc[0])
    assert env.time[0] == pytest.approx(SPEC.control.subgoal_timeout_s)

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pew_runtime.contract.controllers import body_to_wheels
from pew_runtime.contract.navigation import SubgoalEnd
from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.worlds.floorplan import Box, Room, World
from training.envs.base import Task
from training.envs.hl import HLEnvConfig, HLVecEnv
from training.envs.ll import LLEnv, LLEnvConfig, LLVecEnv
from training.envs.perception import PewLabelPerception
from training.worlds.nav_worlds import NavWorld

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


def test_a_collision_margin_counts_a_near_miss(room):
    """8 mm from the wall's cells: no collision by overlap, a collision with a 1 cm margin."""
    outcomes = {}
    for margin in (0.0, 0.01):
        env = LLVecEnv(LLEnvConfig(n_envs=1, collision_margin_m=margin), worlds=room)
        env.reset(seed=0)
        env.poses[0] = (0.1 + SPEC.robot.body_radius + 0.008, 3.0, math.pi)  # facing the wall
        env.goals[0] = (3.0, 3.0)
        _, r, term, _, info = env.step(np.zeros((1, 2)))  # standing still
        outcomes[margin] = (bool(term[0]), bool(info["collided"][0]), float(r[0]))
    assert outcomes[0.0][:2] == (False, False)
    assert outcomes[0.01] == (True, True, -3.0)


def test_ll_arrivals_chain_into_moving_starts_and_unchained_runs_replay(room):
    """chain_prob: an arrival's next episode starts where it ended, wheels turning; the draws
    come from a stream of their own, so until an arrival the run is that of chain_prob 0."""
    plain = LLVecEnv(LLEnvConfig(n_envs=4), worlds=room)
    chain = LLVecEnv(LLEnvConfig(n_envs=4, chain_prob=1.0), worlds=room)
    obs_p, obs_c = plain.reset(seed=5), chain.reset(seed=5)
    radius = SPEC.control.subgoal_radius
    for _ in range(150):
        np.testing.assert_array_equal(obs_p, obs_c)
        old_goals = chain.goals.copy()
        obs_p, _, _, _, info_p = plain.step(go_to(obs_p))
        obs_c, _, _, _, info_c = chain.step(go_to(obs_c))
        done = info_c.get("done_idx", np.zeros(0, dtype=int))
        if info_c["arrived"][done].any():
            break
    else:
        pytest.fail("no scripted robot arrived")
    assert not info_p["chained"].any()  # chain_prob 0 never chains
    for j, k in enumerate(done):
        arrived = bool(info_c["arrived"][k])
        assert info_c["chained"][j] == arrived
        if arrived:  # where it arrived, still moving, with a fresh subgoal and clock
            assert np.hypot(*(chain.poses[k, :2] - old_goals[k])) <= radius + 1e-9
            assert np.abs(chain.wheels[k]).max() > 0.0
            assert not np.allclose(chain.goals[k], old_goals[k]) and chain.steps[k] == 0
            np.testing.assert_allclose(obs_c[k, -2:], chain.wheels[k])  # it sees its speed
        else:  # a timeout or a collision starts afresh, from rest
            assert not chain.wheels[k].any()


def test_ll_chain_prob_outside_0_1_is_refused(room):
    with pytest.raises(ValueError, match="chain_prob must be in \\[0, 1\\]"):
        LLVecEnv(LLEnvConfig(chain_prob=1.5), worlds=room)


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


def test_flat_reward_constants_shape_each_outcome(room):
    """The flat baselines' reward (eq. 7 toward the final target) with overridden constants:
    progress times ``c_d`` plus the step cost, the step cost alone while turning in place, and
    the arrival and collision rewards replacing both."""
    from training.envs.flat import FlatEnvConfig, FlatNavVecEnv, parse_reward

    over = parse_reward("arrive=50,collision=-25,progress=4,step=-0.1")
    env = FlatNavVecEnv(FlatEnvConfig(n_envs=1, **over), worlds=room)
    env.reset(seed=0)
    env.poses[0], env.goals[0] = (2.0, 3.0, 0.0), (5.0, 3.0)
    env.dist[:] = 3.0
    _, r, term, _, _ = env.step(np.array([[1.0, 1.0]]))
    assert not term[0]
    assert r[0] == pytest.approx(4 * (3.0 - env.dist[0]) - 0.1, abs=1e-6) and r[0] > 0
    _, r, _, _, _ = env.step(np.array([[-1.0, 1.0]]))  # in place: no progress, only time
    assert r[0] == pytest.approx(-0.1, abs=0.05)
    env.poses[0] = (4.9, 3.0, 0.0)  # within the goal radius of (5, 3) after a step
    env.dist[:] = 0.1
    _, r, term, _, info = env.step(np.zeros((1, 2)))
    assert term[0] and info["arrived"][0] and r[0] == 50.0
    env.reset(seed=1)
    env.poses[0], env.goals[0] = (0.30, 3.0, math.pi), (5.0, 3.0)
    _, r, term, _, info = env.step(np.array([[1.0, 1.0]]))
    assert term[0] and info["collided"][0] and r[0] == -25.0

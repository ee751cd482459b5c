"""The training env's actuation model: ideal is the old path bit for bit; the limits, gains and
delay do what they say; the envs observe the actual wheel speeds under it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.grid.actuation import ROBOT_RANGES, Actuation, ActuationConfig
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.floorplan import Box, World

SPEC = DEFAULT_SPEC
R, SEP, W_MAX = SPEC.robot.wheel_radius, SPEC.robot.wheel_separation, SPEC.robot.max_wheel_speed
DT = SPEC.control.ll_period_s


@pytest.fixture(scope="module")
def backend() -> GridWorldBackend:
    world = World("open", None, (8.0, 8.0), (Box(4.0, 0.05, 4.0, 0.05),))
    return GridWorldBackend.from_world(world, SPEC, 0.05, threads=1)


def test_ideal_actuation_is_the_exact_arc_and_observes_the_command(backend) -> None:
    rng = np.random.default_rng(0)
    act = Actuation(ActuationConfig(), 6, SPEC, np.random.default_rng(1))
    poses = np.column_stack([rng.uniform(2, 6, 6), rng.uniform(2, 6, 6), rng.uniform(-3, 3, 6)])
    idx = np.arange(6)
    for _ in range(5):
        commands = rng.uniform(-W_MAX, W_MAX, (6, 2))
        expected = backend.step_diff_drive(poses, commands, DT)
        poses = act.move(backend, poses, commands, idx, DT)
        assert np.array_equal(poses, expected)
        assert np.array_equal(act.wheels(idx), commands)


def test_acceleration_limits_ramp_the_body_velocity(backend) -> None:
    a_lin, a_ang = 2.0, 10.0
    act = Actuation(
        ActuationConfig(accel_lin=(a_lin, a_lin), accel_ang=(a_ang, a_ang)),
        2,
        SPEC,
        np.random.default_rng(0),
    )
    idx = np.arange(2)
    poses = np.array([[4.0, 4.0, 0.0], [4.0, 4.0, 0.0]])
    commands = np.array([[W_MAX, W_MAX], [-W_MAX, W_MAX]])  # full straight, full turn
    poses = act.move(backend, poses, commands, idx, DT)
    # after one period: v = a_lin * dt (below 0.5 m/s), w = a_ang * dt (below 4.35 rad/s)
    assert act.velocity[0, 0] == pytest.approx(a_lin * DT)
    assert act.velocity[1, 1] == pytest.approx(a_ang * DT)
    # the distance of a linear ramp: a t^2 / 2, integrated in substeps (exact at their ends)
    assert poses[0, 0] - 4.0 == pytest.approx(a_lin * DT**2 / 2, rel=0.25)
    for _ in range(10):
        poses = act.move(backend, poses, commands, idx, DT)
    v_top, w_top = R * W_MAX, 2 * R * W_MAX / SEP
    assert act.velocity[0, 0] == pytest.approx(v_top) and act.velocity[1, 1] == pytest.approx(w_top)
    assert np.allclose(act.wheels(idx), commands)  # the observation: the actual, now at target


def test_delay_keeps_the_previous_command_and_gain_scales_each_wheel(backend) -> None:
    idx = np.arange(1)
    start = np.array([[4.0, 4.0, 0.0]])
    straight = np.array([[10.0, 10.0]])
    late = Actuation(ActuationConfig(delay_s=(0.04, 0.04)), 1, SPEC, np.random.default_rng(0))
    moved = late.move(backend, start, straight, idx, DT)[0, 0] - 4.0
    assert moved == pytest.approx(R * 10.0 * (DT - 0.04))  # the first 0.04 s ran the old zero
    bent = Actuation(ActuationConfig(wheel_gain=(0.9, 1.1)), 1, SPEC, np.random.default_rng(3))
    gain = bent.gain[0].copy()
    assert np.all((gain >= 0.9) & (gain <= 1.1)) and gain[0] != gain[1]
    pose = bent.move(backend, start, straight, idx, DT)
    assert np.allclose(bent.wheels(idx)[0], 10.0 * gain)
    assert math.copysign(1, pose[0, 2]) == math.copysign(1, gain[1] - gain[0])  # curves


def test_draws_stay_in_their_ranges_and_differ_per_robot() -> None:
    act = Actuation(ROBOT_RANGES, 200, SPEC, np.random.default_rng(0))
    for values, (lo, hi) in (
        (act.accel[:, 0], ROBOT_RANGES.accel_lin),
        (act.accel[:, 1], ROBOT_RANGES.accel_ang),
        (act.gain.ravel(), ROBOT_RANGES.wheel_gain),
        (act.delay, ROBOT_RANGES.delay_s),
    ):
        assert values.min() >= lo and values.max() <= hi
        assert values.std() > 0.2 * (hi - lo) / math.sqrt(12)
    before = act.accel[:10].copy()
    act.reset(np.arange(10))
    assert not np.array_equal(before, act.accel[:10])  # a new episode, a new robot


def test_bad_ranges_are_refused() -> None:
    with pytest.raises(ValueError, match="accel_lin"):
        ActuationConfig(accel_lin=(3.0, 1.0))
    with pytest.raises(ValueError, match="> 0"):
        ActuationConfig(accel_lin=(0.0, 1.0))
    with pytest.raises(ValueError, match="substeps"):
        ActuationConfig(substeps=0)


def test_the_ll_env_observes_actual_wheel_speeds_under_dynamics() -> None:
    from training.envs.ll import LLEnvConfig, LLVecEnv

    ideal = LLVecEnv(LLEnvConfig(n_envs=2, world_seeds=(1000,)), SPEC, seed=0)
    slow = LLVecEnv(
        LLEnvConfig(
            n_envs=2,
            world_seeds=(1000,),
            actuation=ActuationConfig(accel_lin=(1.0, 1.0), accel_ang=(5.0, 5.0)),
        ),
        SPEC,
        seed=0,
    )
    for env in (ideal, slow):
        env.reset(seed=0)
    full = np.ones((2, 2))
    obs_ideal = ideal.step(full)[0]
    obs_slow = slow.step(full)[0]
    wheels = slice(SPEC.ll_obs_dim - 2, SPEC.ll_obs_dim)
    assert np.allclose(obs_ideal[:, wheels], W_MAX)
    v = R * obs_slow[:, wheels].mean(axis=1)
    assert np.allclose(v, 1.0 * DT, atol=1e-5)  # 1 m/s^2 for 0.1 s
    assert np.all(slow.poses[:, :2] != ideal.poses[:, :2])

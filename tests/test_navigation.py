"""The navigation rules (pew_runtime.contract.navigation), and the HL env and the runtime agreeing
on them.

The cross-check runs one action sequence through ``training.envs.hl.HLVecEnv`` and through the
runtime in lockstep (``navigation.decisions = "subgoal-end"``, as ``eval --through-runtime``
runs it),
on the same world backend with the same scripted LL, and compares every subgoal and how each
ended.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Callable

import numpy as np
import pytest

from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.contract.navigation import (
    SubgoalEnd,
    decode_action,
    far_subgoal_m,
    gave_up,
    goal_end,
    parse_end,
    subgoal_end,
    time_up,
)
from pew_runtime.contract.observation import grid_subgoals, rotation_angles, to_world_frame
from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.types import Clock, GoalPose, Odometry, Scan
from training.envs.base import Task
from training.envs.episodes import behaviour_counts
from training.envs.hl import HLEnvConfig, HLVecEnv
from training.worlds.nav_worlds import NavWorld

SPEC = DEFAULT_SPEC
T = SPEC.control.subgoal_timeout_s
N_GRID = SPEC.subgoals.n_grid


# ------------------------------------------------------------------------------------------
# The rules themselves


def test_decode_action_gives_grid_points_in_the_world_frame_and_rotations() -> None:
    pose = np.array([2.0, -1.0, math.pi / 3])
    for action in range(N_GRID):
        target = decode_action(action, pose, SPEC)
        expected = to_world_frame(pose, grid_subgoals(SPEC)[action][None])[0]
        assert target.kind == "grid" and target.rotation is None
        np.testing.assert_allclose(target.xy, expected, atol=1e-12)
    for action in range(N_GRID, SPEC.subgoals.n_actions):
        target = decode_action(action, pose, SPEC)
        assert target.kind == "rotation" and target.rotation is not None
        assert target.rotation.relative == rotation_angles(SPEC)[action - N_GRID]
        np.testing.assert_array_equal(target.xy, pose[:2])  # the turn starts here
    with pytest.raises(ValueError, match=r"action 23 is outside the action space 0\.\.22"):
        decode_action(SPEC.subgoals.n_actions, pose, SPEC)
    with pytest.raises(ValueError, match="outside the action space"):
        decode_action(-1, pose, SPEC)


def test_goal_end_puts_contact_before_arrival() -> None:
    r = SPEC.control.goal_radius
    assert goal_end(r, True, SPEC) is SubgoalEnd.COLLISION  # as the sim bridge judges
    assert goal_end(r, False, SPEC) is SubgoalEnd.ARRIVED
    assert goal_end(r + 1e-9, False, SPEC) is None


def test_subgoal_end_rules_and_their_order() -> None:
    r = SPEC.control.subgoal_radius
    kw = {"spec": SPEC, "far_m": far_subgoal_m(SPEC)}
    grid = {"rotation": False, "turned": False, **kw}
    assert subgoal_end(distance=r, elapsed_s=T, episode_over=True, **grid) is SubgoalEnd.REACHED
    assert subgoal_end(distance=1.0, elapsed_s=1.0, **grid) is None
    assert subgoal_end(distance=math.nan, elapsed_s=0.0, **grid) is SubgoalEnd.ABANDONED
    assert subgoal_end(distance=kw["far_m"] + 0.1, elapsed_s=0.0, **grid) is SubgoalEnd.ABANDONED
    end = subgoal_end(distance=1.0, elapsed_s=T, episode_over=True, **grid)
    assert end is SubgoalEnd.EPISODE_TIMEOUT  # the episode's limit before the subgoal's
    # T seconds mean T / period ticks although float sums of ticks fall a hair short of T
    ticks = round(T / SPEC.control.ll_period_s)
    assert subgoal_end(distance=1.0, elapsed_s=sum([0.1] * ticks), **grid) is SubgoalEnd.TIMED_OUT
    assert subgoal_end(distance=1.0, elapsed_s=sum([0.1] * (ticks - 1)), **grid) is None
    turn = {"rotation": True, "distance": math.nan, **kw}  # a rotation has no distance
    assert subgoal_end(turned=True, elapsed_s=0.0, **turn) is SubgoalEnd.ROTATED
    assert subgoal_end(turned=False, elapsed_s=0.0, **turn) is None
    assert subgoal_end(turned=False, elapsed_s=T, **turn) is SubgoalEnd.TIMED_OUT
    assert time_up(119.99999999999746, 120.0) and not time_up(119.9, 120.0)


def test_one_enum_names_the_ends() -> None:
    assert parse_end("timed_out") is SubgoalEnd.TIMED_OUT
    assert parse_end("rotated").value == "rotated"
    with pytest.raises(ValueError, match=r"unknown subgoal end 'late'.*timed_out"):
        parse_end("late")
    with pytest.raises(ValueError, match="unknown subgoal end 'overtime'"):
        parse_end("overtime")
    assert [e for e in ("timed_out", "abandoned", "reached") if gave_up(e)] == [
        "timed_out",
        "abandoned",
    ]
    # the records count an end by its value, enum or string alike
    named = behaviour_counts([0, 1], ["timed_out", "reached"], SPEC)
    assert named == behaviour_counts([0, 1], [SubgoalEnd.TIMED_OUT, SubgoalEnd.REACHED], SPEC)
    assert named["abandoned_subgoals"] == 1


# ------------------------------------------------------------------------------------------
# The HL env and the runtime follow the same rules


def _open_room() -> NavWorld:
    from sim_bridge.worlds.floorplan import Box, Room, World

    w, h, t = 8.0, 6.0, 0.1
    walls = (
        Box(w / 2, t / 2, w / 2, t / 2),
        Box(w / 2, h - t / 2, w / 2, t / 2),
        Box(t / 2, h / 2, t / 2, h / 2),
        Box(w - t / 2, h / 2, t / 2, h / 2),
    )
    return NavWorld(World("open-room", None, (w, h), walls, (Room(t, t, w - t, h - t),)), SPEC)


@pytest.fixture(scope="module")
def room() -> NavWorld:
    return _open_room()


def _scripted_ll(speed: float) -> Callable[[np.ndarray], np.ndarray]:
    """Turn toward the subgoal and drive at ``speed`` of a go-to controller; actions in
    [-1, 1]. It reads only the subgoal's polar part, which both sides compute in float64."""
    from pew_runtime.contract.controllers import body_to_wheels

    col = SPEC.lidar.policy_beams

    def policy(obs: np.ndarray) -> np.ndarray:
        d, th = obs[:, col].astype(np.float64), obs[:, col + 1].astype(np.float64)
        v = speed * np.clip(d, 0.0, 1.0) * 0.45 * np.clip(np.cos(th), 0.0, None)
        wheels = body_to_wheels(v, 2.5 * th, SPEC) / SPEC.robot.max_wheel_speed
        return np.clip(wheels, -1.0, 1.0)

    return policy


START, GOAL = (1.0, 3.0, 0.0), (5.6, 3.3)


def _through_env(room: NavWorld, policy, actions: list[int]) -> tuple[list, list[str]]:
    env = HLVecEnv(HLEnvConfig(n_envs=1), policy, worlds=[room])
    env.reset(tasks=[Task(0, START, GOAL)])
    ends: list[str] = []
    for action in actions:
        _, _, term, trunc, info = env.step(np.array([action]))
        ends.append(str(info["step_outcome"][0]))
        if term[0] or trunc[0]:
            break
    return [tuple(float(v) for v in xy) for xy in env.subgoal_log[0]], ends


def _through_runtime(room: NavWorld, policy, actions: list[int]) -> tuple[list, list[str]]:
    """The runtime in lockstep on the env's world backend: this harness plays the bridge."""
    cfg = RuntimeConfig()
    cfg = dataclasses.replace(
        cfg,
        sim=dataclasses.replace(cfg.sim, enabled=True),
        navigation=dataclasses.replace(cfg.navigation, decisions="subgoal-end"),
    )
    queue = list(actions)
    asked: list[int] = []

    class HL:
        def run(self, **_: np.ndarray) -> dict[str, np.ndarray]:
            asked.append(queue.pop(0) if queue else -2)  # -2: the sequence ran out
            return {"action": np.array([max(asked[-1], 0)], np.int64)}

    class LL:
        def run(self, obs: np.ndarray) -> dict[str, np.ndarray]:
            wheels = policy(np.asarray(obs).reshape(1, -1)) * SPEC.robot.max_wheel_speed
            return {"wheel_speeds": wheels.astype(np.float32)}

    sent: list[tuple[str, object]] = []
    out = types.SimpleNamespace(put=lambda topic, msg: sent.append((topic, msg)), close=list)
    clock = FakeClock()
    inputs = Inputs.create(SPEC, cfg, clock)
    rt = Runtime({"hl-lidar": HL(), "ll": LL()}, inputs, out, SPEC, cfg, clock=clock)
    ends: list[str] = []
    end_subgoal = rt.nav.end_subgoal

    def recorded(pose: np.ndarray, now: float) -> SubgoalEnd | None:
        end = end_subgoal(pose, now)
        if end is not None:
            ends.append(str(end))
        return end

    rt.nav.end_subgoal = recorded  # type: ignore[method-assign]
    # As the bridge does: the goal goes out one step before the episode's first (lockstep takes
    # a goal from the first step stamped after it).
    rt.inputs.goal.offer(GoalPose(0.0, GOAL[0], GOAL[1]))
    pose, wheels = np.array(START, np.float64), np.zeros(2)
    dt = SPEC.control.ll_period_s
    for step in range(int(HLEnvConfig().episode_time_s / dt)):
        t = round((step + 1) * dt, 9)
        v, w = wheels_to_body(wheels, SPEC)
        rt.inputs.clock.offer(Clock(t))
        rt.inputs.odom.offer(Odometry(t, pose[0], pose[1], pose[2], vx=float(v), wz=float(w)))
        ranges = room.backend.cast(pose).astype(np.float32)
        rt.inputs.scan.offer(Scan.for_spec(t, ranges, SPEC))
        assert rt.sim_step(wait_s=0.0)
        if -2 in asked or rt.state() != NavState.NAVIGATING:
            break
        cmd = [m for topic, m in sent if topic == "cmd_wheels"][-1]
        wheels = np.array([cmd.left, cmd.right])
        pose = room.backend.step_diff_drive(pose[None], wheels[None], dt)[0]
        assert not room.backend.collides(pose[None, :2])[0]
    if rt.state() == NavState.ARRIVED:
        ends.append(str(SubgoalEnd.ARRIVED))  # the goal's end is the last subgoal's end
    assert rt.snapshot()["counts"]["errors"] == 0, rt.last_error
    grid = iter(0 <= a < N_GRID for a in asked)  # (not the decision past the sequence's end)
    subgoals = [(m.x, m.y) for topic, m in sent if topic == "subgoal" and next(grid)]
    return subgoals, ends


@pytest.mark.parametrize(
    ("speed", "actions", "must_see"),
    [
        # a go-to LL: turns, grid subgoals reached, the goal reached at last
        (1.0, [11, 12, 7, 10, 4, 9, 7, 3, 7, 7, 7], {"rotated", "reached", "arrived"}),
        # an LL too slow to reach any grid subgoal within T: each one times out
        (0.05, [7, 11, 7], {"timed_out", "rotated"}),
    ],
)
def test_hl_env_and_runtime_give_the_same_subgoals_and_ends(
    room: NavWorld, speed: float, actions: list[int], must_see: set[str]
) -> None:
    policy = _scripted_ll(speed)
    env_subgoals, env_ends = _through_env(room, policy, actions)
    rt_subgoals, rt_ends = _through_runtime(room, policy, actions)
    assert must_see <= set(env_ends)  # the sequence exercises the rules it claims to
    assert rt_ends == env_ends
    assert len(rt_subgoals) == len(env_subgoals)
    np.testing.assert_allclose(rt_subgoals, env_subgoals, atol=1e-6)


def test_greedy_allowed_skips_the_turn_back_and_the_runtime_config_has_the_switch():
    from pew_runtime.contract.navigation import greedy_allowed
    from pew_runtime.node.config import load_config

    n_grid = SPEC.subgoals.n_grid
    q = np.zeros((2, SPEC.subgoals.n_actions))
    q[:, n_grid + 1] = 5.0  # the best: a turn the other way from action n_grid's
    q[:, 2] = 1.0  # next best: a grid subgoal
    got = greedy_allowed(q, np.array([n_grid, -1]), SPEC)
    assert got.tolist() == [2, n_grid + 1]  # masked after a turn, free at the first decision
    assert load_config(None).navigation.no_turn_back is None  # unset: as the HL was trained

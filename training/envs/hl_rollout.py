"""One HL decision's control ticks for every robot in one numba call: the HL env's fast path.

:meth:`training.envs.hl.HLVecEnv.step` runs each robot's subgoal tick by tick until the
navigation rules end it. Its Python loop (``HLVecEnv._subgoals``) makes some twenty numpy
and kernel calls per tick for the ~5 of 16 robots still moving, for up to 80 ticks (the
subgoal timeout) per decision, so the calls, not their arithmetic, were most of an
``hl-lidar`` step
(``benchmarks/bench_hl_env.py --profile``).
:func:`run_subgoals` runs the same loop compiled: the LL observation (``fast_obs.ll_rows``),
the LL (``fast_policy.mlp_rows``), the rotation controller, the actuation model, the arc
kinematics, the lidar and contact kernels (``sim_bridge.grid.multi_grid``) and the end rules.

It is a second statement of rules that live in ``pew_runtime`` (``navigation.goal_end`` /
``subgoal_end`` / ``time_up``, ``controllers.RotationTask``) and ``sim_bridge.grid.actuation``,
written in the same float operations in the same order. tests/test_hl_rollout.py runs both
loops from the same states (grid and rotation subgoals, collisions, arrivals, timeouts, the
episode limit, the randomised robot, a contact margin, several worlds) with the same
:class:`training.nets.fast_policy.CompiledMLP` and holds every output to the Python loop's bits, so
a change to one that the other does not follow fails there.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pew_runtime.contract.navigation import TIME_EPS_S, SubgoalEnd
from sim_bridge.grid.fast_backend import diff_drive
from sim_bridge.grid.multi_grid import cast_multi, collides_multi
from training.envs.fast_obs import ll_rows
from training.nets.fast_policy import mlp_rows

# The kernel's end codes, in this order; -1: still going.
END_NAMES = (
    SubgoalEnd.COLLISION,
    SubgoalEnd.ARRIVED,
    SubgoalEnd.REACHED,
    SubgoalEnd.ROTATED,
    SubgoalEnd.ABANDONED,
    SubgoalEnd.EPISODE_TIMEOUT,
    SubgoalEnd.TIMED_OUT,
)
_COLLISION, _ARRIVED, _REACHED, _ROTATED, _ABANDONED, _EPISODE_TIMEOUT, _TIMED_OUT = range(7)


@nb.njit(cache=True)
def _time_up(elapsed: float, limit: float) -> bool:
    return elapsed >= limit - TIME_EPS_S  # navigation.time_up


@nb.njit(cache=True)
def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi  # observation.wrap_angle of a float


@nb.njit(cache=True)
def _end_after_move(
    d_goal: float,
    collided: bool,
    rotation: bool,
    d_sub: float,
    elapsed: float,
    episode_over: bool,
    c: np.ndarray,
) -> int:
    """navigation.goal_end, else navigation.subgoal_end(turned=False, far_m=inf)."""
    if collided:
        return _COLLISION
    if d_goal <= c[0]:
        return _ARRIVED
    if not rotation:
        if d_sub <= c[1]:
            return _REACHED
        if not d_sub <= math.inf:
            return _ABANDONED
    if episode_over:
        return _EPISODE_TIMEOUT
    if _time_up(elapsed, c[2]):
        return _TIMED_OUT
    return -1


@nb.njit(cache=True)
def _move(
    k: int,
    command: np.ndarray,
    poses: np.ndarray,
    act: tuple,
    substeps: int,
    ideal: bool,
    dt: float,
    robot: np.ndarray,
    pose_out: np.ndarray,
) -> None:
    """sim_bridge.grid.actuation.Actuation.move for robot ``k``: its new pose into ``pose_out``
    (1, 3); updates its actuation state (velocity, actual wheels, previous command)."""
    velocity, actual, previous, accel, gain, delay = act
    radius, separation, limit = robot[0], robot[1], robot[2]
    half = separation / 2
    wl = min(max(command[0], -limit), limit)
    wr = min(max(command[1], -limit), limit)
    pose_in = poses[k : k + 1]
    wheels = np.empty((1, 2))
    if ideal:
        actual[k, 0], actual[k, 1] = wl, wr
        previous[k, 0], previous[k, 1] = wl, wr
        wheels[0, 0], wheels[0, 1] = wl, wr
        diff_drive(pose_in, wheels, dt, radius, separation, limit, pose_out)
        return
    h = dt / substeps
    pose_out[0, :] = pose_in[0, :]
    v, w = velocity[k, 0], velocity[k, 1]
    prev_l, prev_r = previous[k, 0] * gain[k, 0], previous[k, 1] * gain[k, 1]
    cur_l, cur_r = wl * gain[k, 0], wr * gain[k, 1]
    step_in = np.empty((1, 3))
    for s in range(substeps):
        if s * h >= delay[k] - 1e-9:
            tl, tr = cur_l, cur_r
        else:
            tl, tr = prev_l, prev_r
        # wheels_to_body, the clipped ramp, body_to_wheels, the wheel clip, wheels_to_body
        tv = radius * (tl + tr) / 2
        tw = radius * (tr - tl) / separation
        v = v + min(max(tv - v, -accel[k, 0] * h), accel[k, 0] * h)
        w = w + min(max(tw - w, -accel[k, 1] * h), accel[k, 1] * h)
        ql = min(max((v - w * half) / radius, -limit), limit)
        qr = min(max((v + w * half) / radius, -limit), limit)
        v = radius * (ql + qr) / 2
        w = radius * (qr - ql) / separation
        wheels[0, 0], wheels[0, 1] = ql, qr
        step_in[0, :] = pose_out[0, :]
        diff_drive(step_in, wheels, h, radius, separation, limit, pose_out)
    actual[k, 0], actual[k, 1] = wheels[0, 0], wheels[0, 1]
    velocity[k, 0], velocity[k, 1] = v, w
    previous[k, 0], previous[k, 1] = wl, wr


@nb.njit(cache=True)
def run_subgoals(
    active: np.ndarray,
    is_grid: np.ndarray,
    subgoal_xy: np.ndarray,
    rot_remaining: np.ndarray,
    rot_last_yaw: np.ndarray,
    goals: np.ndarray,
    poses: np.ndarray,
    scans: np.ndarray,
    wheels: np.ndarray,
    time: np.ndarray,
    path: np.ndarray,
    act: tuple,
    substeps: int,
    ideal: bool,
    weights: nb.typed.List,
    biases: nb.typed.List,
    tanh_out: bool,
    world_of: np.ndarray,
    grid: tuple,
    lidar: np.ndarray,
    robot: np.ndarray,
    rules: np.ndarray,
    trajectory: np.ndarray,
    steps: np.ndarray,
    outcome: np.ndarray,
) -> None:
    """Run every ``active`` robot's subgoal to its end, as HLVecEnv._subgoals (Python) does.

    Updates ``poses``, ``scans``, ``wheels``, ``time``, ``path`` and the actuation state
    ``act`` in place; writes each robot's end code (END_NAMES) to ``outcome``, its positions
    after each tick to ``trajectory[:steps[k], k]``. ``grid``: MultiGrid's arrays; ``lidar``:
    (group, range_min, range_max, angle_min, increment, beam_cos..., beam_sin...); ``robot``:
    (wheel radius, separation, max wheel speed, max angular speed, collision radius);
    ``rules``: (goal radius, subgoal radius, subgoal timeout, rotation tolerance, period,
    episode time)."""
    n, beams = scans.shape
    stack, shapes, origins, resolution, segments, starts, tiles = grid
    group = int(lidar[0])
    range_min, range_max, angle_min, increment = lidar[1], lidar[2], lidar[3], lidar[4]
    beam_cos, beam_sin = lidar[5 : 5 + beams], lidar[5 + beams : 5 + 2 * beams]
    rmin32, rmax32 = np.float32(range_min), np.float32(range_max)
    max_wheel, max_ang, body = robot[2], robot[3], robot[4]
    dt, episode_time, tolerance = rules[4], rules[5], rules[3]
    obs = np.empty((n, 4 + beams // group), dtype=np.float32)
    one = np.zeros(1, dtype=np.int64)
    command = np.empty((n, 2))
    new_pose = np.empty((1, 3))
    hit = np.empty(1, dtype=np.bool_)
    ticks = 0
    while True:
        # Commands for every robot still going: the LL for grid subgoals (one batch), the
        # rotation controller for turns, which may end a turn before it moves.
        rows = 0
        for k in range(n):
            if active[k] and is_grid[k]:
                one[0] = k
                ll_rows(scans, poses, subgoal_xy, wheels, one, group, rmin32, rmax32, obs[rows:])
                rows += 1
        out = mlp_rows(obs[:rows], weights, biases, tanh_out)
        row = 0
        moving = 0
        for k in range(n):
            if not active[k]:
                continue
            if is_grid[k]:
                for c in range(2):
                    a = min(max(out[row, c], np.float32(-1.0)), np.float32(1.0))
                    command[k, c] = a * np.float32(max_wheel)
                row += 1
            else:  # controllers.RotationTask.command
                yaw = poses[k, 2]
                rot_remaining[k] -= _wrap(yaw - rot_last_yaw[k])
                rot_last_yaw[k] = yaw
                if abs(rot_remaining[k]) <= tolerance:
                    outcome[k], active[k] = _ROTATED, False
                    continue
                w_lim, w_floor = 0.5 * max_ang, 0.15 * max_ang
                w = min(max(2.5 * rot_remaining[k], -w_lim), w_lim)
                if 0 < abs(w) < w_floor:
                    w = math.copysign(w_floor, w)
                half = robot[1] / 2
                command[k, 0] = (0.0 - w * half) / robot[0]
                command[k, 1] = (0.0 + w * half) / robot[0]
            moving += 1
        if moving == 0:
            return
        ticks += 1
        for k in range(n):
            if not active[k]:
                continue
            bx, by = poses[k, 0], poses[k, 1]
            _move(k, command[k], poses, act, substeps, ideal, dt, robot, new_pose)
            poses[k, 0], poses[k, 1], poses[k, 2] = new_pose[0, 0], new_pose[0, 1], new_pose[0, 2]
            # The env's own kernels on this one robot, so the fast-math flags and the
            # bits are theirs.
            cast_multi(
                stack, shapes, origins, resolution, segments, starts, tiles,
                world_of[k : k + 1], poses[k : k + 1], beam_cos, beam_sin, angle_min,
                increment, range_min, range_max, scans[k : k + 1],
            )  # fmt: skip
            collides_multi(
                stack, shapes, origins, resolution, world_of[k : k + 1], poses[k : k + 1, :2],
                body, hit,
            )  # fmt: skip
            path[k] += math.hypot(poses[k, 0] - bx, poses[k, 1] - by)
            wheels[k, 0], wheels[k, 1] = act[1][k, 0], act[1][k, 1]
            time[k] += dt
            if steps[k] >= trajectory.shape[0]:
                raise ValueError("a subgoal ran past the trajectory buffer (subgoal timeout?)")
            trajectory[steps[k], k, 0], trajectory[steps[k], k, 1] = poses[k, 0], poses[k, 1]
            steps[k] += 1
            d_goal = math.hypot(goals[k, 0] - poses[k, 0], goals[k, 1] - poses[k, 1])
            d_sub = math.hypot(subgoal_xy[k, 0] - poses[k, 0], subgoal_xy[k, 1] - poses[k, 1])
            end = _end_after_move(
                d_goal,
                hit[0],
                not is_grid[k],
                d_sub,
                ticks * dt,
                _time_up(time[k], episode_time),
                rules,
            )
            if end >= 0:
                outcome[k], active[k] = end, False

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
:class:`training.nets.fast_policy.CompiledMLP` and holds every outcome to the Python loop's and
every number to it within rounding (fast-math kernels round one robot and a batch differently),
so a change to one that the other does not follow fails there.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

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


# What run_subgoals reads and writes, by name (numba passes named tuples into nopython code as
# structs: an attribute is a field read, no lookup). The HL env builds the constant ones once.


class Subgoals(NamedTuple):
    """This decision's subgoals, (n,) or (n, 2); ``active`` and the rotation progress change."""

    active: np.ndarray  # bool: the robot's subgoal has not ended
    is_grid: np.ndarray  # bool: a grid subgoal (the LL drives), else a rotation
    xy: np.ndarray  # grid subgoals' points (world frame)
    rot_remaining: np.ndarray  # rotations: the angle still to turn (controllers.RotationTask)
    rot_last_yaw: np.ndarray  # rotations: the yaw at the last command


class Robots(NamedTuple):
    """The env's per-robot state, updated in place (HLVecEnv's arrays of the same names)."""

    goals: np.ndarray
    poses: np.ndarray
    scans: np.ndarray  # (n, beams) float32
    wheels: np.ndarray
    time: np.ndarray
    path: np.ndarray
    world_of: np.ndarray


class ActuationState(NamedTuple):
    """sim_bridge.grid.actuation.Actuation's arrays (updated in place) and settings."""

    velocity: np.ndarray
    actual: np.ndarray
    previous: np.ndarray
    accel: np.ndarray
    gain: np.ndarray
    delay: np.ndarray
    substeps: int
    ideal: bool


class LLNet(NamedTuple):
    """A CompiledMLP's layers (training.nets.fast_policy.mlp_rows)."""

    weights: Any  # numba typed List of float32 (in, out) matrices
    biases: Any
    tanh_out: bool


class Grid(NamedTuple):
    """MultiGrid.kernel_arrays(), in that order: every world's cells for the lidar and contact."""

    stack: np.ndarray
    shapes: np.ndarray
    origins: np.ndarray
    resolution: float
    segments: np.ndarray
    starts: np.ndarray
    tiles: np.ndarray


class Lidar(NamedTuple):
    group: int  # beams per policy sector
    range_min: float
    range_max: float
    angle_min: float
    increment: float
    beam_cos: np.ndarray  # cos and sin of each beam's angle, as MultiGrid casts them
    beam_sin: np.ndarray


class Body(NamedTuple):
    wheel_radius: float
    wheel_separation: float
    max_wheel_speed: float
    max_angular_speed: float
    collision_radius: float  # body radius plus the env's contact margin


class Rules(NamedTuple):
    """The navigation rules' and the episode's limits (navigation.goal_end, subgoal_end)."""

    goal_radius: float
    subgoal_radius: float
    subgoal_timeout_s: float
    rotation_tolerance_rad: float
    period_s: float  # the LL's control period
    episode_time_s: float


class Trace(NamedTuple):
    """What the loop writes: each robot's positions after each tick, their count, its end."""

    trajectory: np.ndarray  # (ticks, n, 2)
    steps: np.ndarray  # (n,) int64, from 0
    outcome: np.ndarray  # (n,) int64 END_NAMES codes, from -1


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
    rules: Rules,
) -> int:
    """navigation.goal_end, else navigation.subgoal_end(turned=False, far_m=inf)."""
    if collided:
        return _COLLISION
    if d_goal <= rules.goal_radius:
        return _ARRIVED
    if not rotation:
        if d_sub <= rules.subgoal_radius:
            return _REACHED
        if not d_sub <= math.inf:
            return _ABANDONED
    if episode_over:
        return _EPISODE_TIMEOUT
    if _time_up(elapsed, rules.subgoal_timeout_s):
        return _TIMED_OUT
    return -1


@nb.njit(cache=True)
def _move(
    k: int,
    command: np.ndarray,
    poses: np.ndarray,
    act: ActuationState,
    dt: float,
    body: Body,
    pose_out: np.ndarray,
) -> None:
    """sim_bridge.grid.actuation.Actuation.move for robot ``k``: its new pose into ``pose_out``
    (1, 3); updates its actuation state (velocity, actual wheels, previous command)."""
    velocity, actual, previous = act.velocity, act.actual, act.previous
    accel, gain, delay, substeps = act.accel, act.gain, act.delay, act.substeps
    radius, separation, limit = body.wheel_radius, body.wheel_separation, body.max_wheel_speed
    half = separation / 2
    wl = min(max(command[0], -limit), limit)
    wr = min(max(command[1], -limit), limit)
    pose_in = poses[k : k + 1]
    wheels = np.empty((1, 2))
    if act.ideal:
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
    sub: Subgoals,
    robots: Robots,
    act: ActuationState,
    ll: LLNet,
    grid: Grid,
    lidar: Lidar,
    body: Body,
    rules: Rules,
    out: Trace,
) -> None:
    """Run every ``sub.active`` robot's subgoal to its end, as HLVecEnv._subgoals (Python) does.

    Updates ``robots``' poses, scans, wheels, time and path, the actuation state ``act`` and
    ``sub`` (active flags, rotation progress) in place; writes each robot's end code
    (END_NAMES) to ``out.outcome``, its positions after each tick to
    ``out.trajectory[:out.steps[k], k]``."""
    active, is_grid, subgoal_xy = sub.active, sub.is_grid, sub.xy
    rot_remaining, rot_last_yaw = sub.rot_remaining, sub.rot_last_yaw
    goals, poses, scans, wheels = robots.goals, robots.poses, robots.scans, robots.wheels
    time, path, world_of = robots.time, robots.path, robots.world_of
    trajectory, steps, outcome = out.trajectory, out.steps, out.outcome
    n = scans.shape[0]
    group = lidar.group
    rmin32, rmax32 = np.float32(lidar.range_min), np.float32(lidar.range_max)
    max_wheel, max_ang = body.max_wheel_speed, body.max_angular_speed
    dt, tolerance = rules.period_s, rules.rotation_tolerance_rad
    obs = np.empty((n, 4 + scans.shape[1] // group), dtype=np.float32)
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
        actions = mlp_rows(obs[:rows], ll.weights, ll.biases, ll.tanh_out)
        row = 0
        moving = 0
        for k in range(n):
            if not active[k]:
                continue
            if is_grid[k]:
                for c in range(2):
                    a = min(max(actions[row, c], np.float32(-1.0)), np.float32(1.0))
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
                half = body.wheel_separation / 2
                command[k, 0] = (0.0 - w * half) / body.wheel_radius
                command[k, 1] = (0.0 + w * half) / body.wheel_radius
            moving += 1
        if moving == 0:
            return
        ticks += 1
        for k in range(n):
            if not active[k]:
                continue
            bx, by = poses[k, 0], poses[k, 1]
            _move(k, command[k], poses, act, dt, body, new_pose)
            poses[k, 0], poses[k, 1], poses[k, 2] = new_pose[0, 0], new_pose[0, 1], new_pose[0, 2]
            # The env's own kernels on this one robot, so the fast-math flags and the
            # bits are theirs.
            cast_multi(
                grid.stack, grid.shapes, grid.origins, grid.resolution, grid.segments,
                grid.starts, grid.tiles, world_of[k : k + 1], poses[k : k + 1], lidar.beam_cos,
                lidar.beam_sin, lidar.angle_min, lidar.increment, lidar.range_min,
                lidar.range_max, scans[k : k + 1],
            )  # fmt: skip
            collides_multi(
                grid.stack, grid.shapes, grid.origins, grid.resolution, world_of[k : k + 1],
                poses[k : k + 1, :2], body.collision_radius, hit,
            )  # fmt: skip
            path[k] += math.hypot(poses[k, 0] - bx, poses[k, 1] - by)
            wheels[k, 0], wheels[k, 1] = act.actual[k, 0], act.actual[k, 1]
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
                _time_up(time[k], rules.episode_time_s),
                rules,
            )
            if end >= 0:
                outcome[k], active[k] = end, False

"""The navigation rules, written once: what an HL action means, and when a subgoal ends.

The HL env (``training.envs.hl``) and the onboard runtime (``pew_runtime.node.navigator``)
both call these, so a policy is trained on exactly the rules it is deployed with; a test runs
one action sequence through both and compares the subgoals and how each ended
(``tests/test_navigation.py``). Pure: numbers in, numbers out, no clocks or threads.

* :func:`decode_action`: an action of the 23 -> a grid point in the world frame, or an in-place
  rotation (``pew_runtime.contract.controllers.RotationTask``) starting at the current heading.
* :func:`goal_end`: the goal's own end, checked at every control step: contact, then arrival
  (the order the sim bridge judges episodes in).
* :func:`subgoal_end`: the current subgoal's end: reached or rotated, abandoned (the pose jumped
  far from it), the episode's time up, or the subgoal timeout T passed.
* :class:`SubgoalEnd`: the names of all of these.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from pew_runtime.contract.controllers import RotationTask
from pew_runtime.contract.observation import grid_subgoals, rotation_angles, to_world_frame
from pew_runtime.contract.spec import Spec

# Times are float sums of 0.1 s ticks (or sim stamps snapped to nanoseconds: 8.2 - 0.2 comes out
# as 7.999999999999999), so limits are compared with this tolerance: "T seconds" means T / period
# control ticks, in training and on the sim bridge alike.
TIME_EPS_S = 1e-6

# When the HL decides: where the current subgoal ends (as the training env does), or on the
# runtime's fixed HL schedule (the runtime's navigation.decisions setting).
DECISIONS = ("subgoal-end", "schedule")


class SubgoalEnd(StrEnum):
    """How a subgoal ended. The values are what is recorded (the HL env's ``step_outcome``, the
    runtime's navigation counters in diagnostics and in ``eval --through-runtime`` reports)."""

    COLLISION = "collision"  # contact: the goal ends with it
    ARRIVED = "arrived"  # within goal_radius of the final goal
    REACHED = "reached"  # within subgoal_radius of a grid subgoal
    ROTATED = "rotated"  # a rotation turned to within rotation_tolerance_rad
    ABANDONED = "abandoned"  # the pose jumped far from a grid subgoal (odometry reset, teleport)
    EPISODE_TIMEOUT = "episode-timeout"  # the episode's time ran out mid-subgoal
    TIMED_OUT = "timed_out"  # the subgoal timeout T passed
    IDLE = "idle"  # no subgoal at all: an evaluation's slot left without a task


# Ends that give a grid subgoal up before reaching it (``abandoned_subgoals`` in the records).
GAVE_UP = frozenset({SubgoalEnd.TIMED_OUT, SubgoalEnd.ABANDONED})


def parse_end(name: str) -> SubgoalEnd:
    """The end named ``name``; ValueError names the known ones."""
    try:
        return SubgoalEnd(name)
    except ValueError:
        known = ", ".join(e.value for e in SubgoalEnd)
        raise ValueError(f"unknown subgoal end {name!r} (known: {known})") from None


def gave_up(name: str) -> bool:
    """Whether the end named ``name`` (a :class:`SubgoalEnd` value) gave up."""
    return name in GAVE_UP


def time_up(elapsed_s: float, limit_s: float) -> bool:
    """Whether ``elapsed_s`` has reached ``limit_s``, with the float tolerance above."""
    return elapsed_s >= limit_s - TIME_EPS_S


# ------------------------------------------------------------------------------------------
# Decoding


@dataclass(frozen=True)
class SubgoalTarget:
    """What an action asks for: a grid point, or a turn in place (``rotation`` set)."""

    action: int
    xy: np.ndarray  # world frame; for a rotation, where the turn starts
    rotation: RotationTask | None = None

    @property
    def kind(self) -> str:
        return "grid" if self.rotation is None else "rotation"


@functools.lru_cache(maxsize=8)
def _tables(spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    """The grid points (robot frame) and rotation angles of ``spec``, action order."""
    grid, angles = grid_subgoals(spec), rotation_angles(spec)
    grid.flags.writeable = angles.flags.writeable = False  # shared between callers
    return grid, angles


def decode_action(action: int, pose: np.ndarray, spec: Spec) -> SubgoalTarget:
    """The subgoal of ``action`` for a robot at ``pose`` (x, y, yaw) in the world frame.

    Actions ``0..n_grid-1`` are the grid points in front of the robot; the rest turn in place
    by ``spec.subgoals.rotation_angles()``. ValueError for an action outside the space.
    """
    n_grid, n_actions = spec.subgoals.n_grid, spec.subgoals.n_actions
    if not 0 <= action < n_actions:
        raise ValueError(f"action {action} is outside the action space 0..{n_actions - 1}")
    grid, angles = _tables(spec)
    pose = np.asarray(pose, dtype=np.float64)
    if action < n_grid:
        return SubgoalTarget(action, to_world_frame(pose, grid[action][None])[0])
    turn = RotationTask(float(pose[2]), float(angles[action - n_grid]), spec)
    return SubgoalTarget(action, pose[:2].copy(), turn)


def turn_back_mask(previous: np.ndarray, spec: Spec) -> np.ndarray:
    """(n, n_actions) bool, the actions allowed after each robot's ``previous`` action (-1: none
    yet): everything, except that right after a rotation the rotations the other way are not.

    An option of the HL's greedy choice (``navigation.no_turn_back``; off by default, the paper
    has no such rule): in the shipped HL's timeouts most decisions are a turn undoing the one
    before (docs/results.md, "Why PEW adds little: the HL experiments on val", point 2), a
    two-step loop a greedy Q argmax cannot leave by itself.
    """
    n_grid, n_actions = spec.subgoals.n_grid, spec.subgoals.n_actions
    _, angles = _tables(spec)
    sign = np.concatenate([np.zeros(n_grid), np.sign(angles)])  # per action: 0, +1 or -1
    previous = np.asarray(previous, dtype=np.int64).reshape(-1)
    prev_sign = np.where(previous >= n_grid, sign[np.clip(previous, 0, n_actions - 1)], 0.0)
    return ~((prev_sign[:, None] != 0) & (sign[None, :] == -prev_sign[:, None]))


def turn_back_setting(configured: bool | None, trained_with_rule: bool) -> tuple[bool, str]:
    """Whether the runtime applies the turn-back rule, and why (one line for the log).

    ``configured`` is ``navigation.no_turn_back`` (None: not set), ``trained_with_rule`` what
    the HL model's metadata says (``training_config.no_turn_back``). Unset follows the model: a
    policy trained under the rule never learned values for the masked actions (its TD target
    skipped them), so running it without the rule lets untrained values pick its actions.
    """
    if configured is None:
        return trained_with_rule, "on (the HL was trained with it)" if trained_with_rule else "off"
    if trained_with_rule and not configured:
        return False, (
            "off by navigation.no_turn_back = false, but the HL was trained with it: its values "
            "for turn-backs were never trained"
        )
    return configured, f"{'on' if configured else 'off'} (navigation.no_turn_back)"


def greedy_allowed(q_values: np.ndarray, previous: np.ndarray, spec: Spec) -> np.ndarray:
    """(n,) int64: each row's best action among those :func:`turn_back_mask` allows."""
    q = np.asarray(q_values, dtype=np.float64).reshape(len(np.atleast_1d(previous)), -1)
    return np.where(turn_back_mask(previous, spec), q, -np.inf).argmax(axis=1)


# ------------------------------------------------------------------------------------------
# Memory of the places visited


VISIT_CELL_M = 0.5  # the grid that tells a place revisited from one passed through once
MAX_VISIT_CELLS = 16384  # 4,096 m^2 of distinct cells; beyond it the longest unvisited go


class VisitMemory:
    """How often the robot has entered each ``VISIT_CELL_M`` cell of its frame since the goal
    was set (leaving a cell and coming back counts again): the memory the paper's HL lacks.
    Bounded: past ``MAX_VISIT_CELLS`` cells the one entered longest ago is forgotten."""

    def __init__(self, cell_m: float = VISIT_CELL_M) -> None:
        self.cell_m = cell_m
        self._counts: dict[tuple[int, int], int] = {}
        self._last: tuple[int, int] | None = None

    def reset(self) -> None:
        self._counts.clear()
        self._last = None

    def add(self, x: float, y: float) -> None:
        cell = (math.floor(x / self.cell_m), math.floor(y / self.cell_m))
        if cell == self._last:
            return
        self._last = cell
        counts = self._counts
        counts[cell] = counts.pop(cell, 0) + 1  # re-inserted: the newest entry
        if len(counts) > MAX_VISIT_CELLS:
            del counts[next(iter(counts))]

    def entries(self, points: np.ndarray) -> np.ndarray:
        """(n,) how often the robot entered the cell of each of ``points`` (n, 2)."""
        cells = np.floor(np.asarray(points, dtype=np.float64) / self.cell_m).astype(np.int64)
        return np.array([self._counts.get((int(i), int(j)), 0) for i, j in cells], np.float64)


def visit_penalised(
    q_values: np.ndarray, entries: np.ndarray, weight: float, spec: Spec
) -> np.ndarray:
    """One row of Q values with each grid subgoal lowered by ``weight`` x the row's Q spread x
    ``1 - 2 ** -entries`` of its cell (``entries`` per grid subgoal, :meth:`VisitMemory.entries`):
    a place entered once costs half the weight, one entered often nearly all of it, so the HL
    prefers subgoals it has not been to once the ones it has stop paying. Rotations keep theirs."""
    q = np.array(q_values, dtype=np.float64).reshape(-1)
    n_grid = spec.subgoals.n_grid
    spread = float(q.max() - q.min())
    q[:n_grid] -= weight * spread * (1.0 - np.exp2(-np.asarray(entries, dtype=np.float64)))
    return q


def grid_points(pose: np.ndarray, spec: Spec) -> np.ndarray:
    """(n_grid, 2) the grid subgoals of a robot at ``pose`` (x, y, yaw), in its frame."""
    grid, _ = _tables(spec)
    return to_world_frame(np.asarray(pose, dtype=np.float64), grid)


# ------------------------------------------------------------------------------------------
# Ends


def goal_end(distance_to_goal: float, collided: bool, spec: Spec) -> SubgoalEnd | None:
    """COLLISION or ARRIVED if the goal ends here (contact first, as the sim bridge judges an
    episode: an arrival through a wall is a collision), else None."""
    if collided:
        return SubgoalEnd.COLLISION
    if distance_to_goal <= spec.control.goal_radius:
        return SubgoalEnd.ARRIVED
    return None


def subgoal_end(
    *,
    rotation: bool,
    distance: float,
    turned: bool,
    elapsed_s: float,
    spec: Spec,
    far_m: float = math.inf,
    episode_over: bool = False,
) -> SubgoalEnd | None:
    """How the current subgoal ends at this step, or None if it goes on.

    ``rotation``: a turn in place (``turned``: the controller says it is done) rather than a
    grid point ``distance`` m away. A grid subgoal farther than ``far_m`` cannot be the one the
    HL chose (the pose jumped: odometry reset, relocalisation); steering the LL towards it, far
    outside what it was trained on, would be blind, so it is abandoned (a NaN distance too).
    ``elapsed_s``: since the decision; ``episode_over``: the episode's own time is up.
    """
    if rotation:
        if turned:
            return SubgoalEnd.ROTATED
    elif distance <= spec.control.subgoal_radius:
        return SubgoalEnd.REACHED
    elif not distance <= far_m:
        return SubgoalEnd.ABANDONED
    if episode_over:
        return SubgoalEnd.EPISODE_TIMEOUT
    if time_up(elapsed_s, spec.control.subgoal_timeout_s):
        return SubgoalEnd.TIMED_OUT
    return None


def far_subgoal_m(spec: Spec) -> float:
    """Twice the farthest grid point: a grid subgoal farther than this was not chosen from the
    current pose (the HL picks at most ~1.6 m ahead)."""
    return 2.0 * max(math.hypot(x, y) for x, y in spec.subgoals.grid_points())

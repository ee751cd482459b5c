"""The runtime's navigation state: the goal, the current subgoal, and why either ended.

Pure (no threads, no I/O); the runtime's threads call it under the runtime's lock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from pew_runtime.contract.controllers import RotationTask
from pew_runtime.contract.navigation import (
    SubgoalEnd,
    far_subgoal_m,
    goal_end,
    subgoal_end,
)
from pew_runtime.contract.spec import Spec
from pew_runtime.wire.types import Odometry

GOAL_ACTION = -1  # the ActiveSubgoal action of "the goal itself" (DWA)


class NavState(StrEnum):
    IDLE = "idle"
    NAVIGATING = "navigating"
    ARRIVED = "arrived"
    FAILED = "failed"
    STALE = "stopped-stale"  # reported while navigating with stale inputs; never stored


@dataclass
class ActiveSubgoal:
    action: int
    xy: np.ndarray  # odom frame; for a rotation, where the turn started
    started: float  # runtime time (sim time in lockstep) of the decision
    rotation: RotationTask | None = None
    rotated: bool = False  # set by the LL when the turn is done

    @property
    def kind(self) -> str:
        return "grid" if self.rotation is None else "rotation"


class Navigator:
    """Goal, current subgoal and state; the runtime's threads call it under one lock."""

    def __init__(self, spec: Spec, contact_distance: float) -> None:
        self.spec = spec
        self.contact_distance = contact_distance
        self.state = NavState.IDLE
        self.reason = ""
        self.goal: np.ndarray | None = None
        self.goal_version = 0
        self.subgoal: ActiveSubgoal | None = None
        self.last_subgoal: ActiveSubgoal | None = None
        # A grid subgoal this far away was not chosen from the current pose: the pose jumped;
        # it is abandoned and the HL re-plans from the new pose (navigation.subgoal_end).
        self.far_subgoal_m = far_subgoal_m(spec)
        self.counts = dict.fromkeys(
            (
                "goals",
                "decisions",
                "grid_decisions",
                "rotation_decisions",
                SubgoalEnd.REACHED.value,
                SubgoalEnd.ROTATED.value,
                SubgoalEnd.TIMED_OUT.value,
                SubgoalEnd.ABANDONED.value,
                "arrivals",
                "contacts",
            ),
            0,
        )

    def set_goal(self, xy: np.ndarray) -> None:
        self.goal = np.asarray(xy, dtype=np.float64)
        self.goal_version += 1
        self.state, self.reason, self.subgoal = NavState.NAVIGATING, "", None
        self.counts["goals"] += 1

    def clear(self, reason: str) -> None:
        """Drop the goal (idle, stopped) with ``reason``: its coordinates no longer mean what
        they meant (a new time line, a goal that cannot be brought to odom yet)."""
        if self.goal is not None or self.state == NavState.NAVIGATING:
            self.goal_version += 1  # an HL decision under way for the old goal is dropped
        self.state, self.reason, self.goal, self.subgoal = NavState.IDLE, reason, None, None

    def fail(self, reason: str) -> None:
        if self.state == NavState.NAVIGATING:
            self.state, self.reason, self.subgoal = NavState.FAILED, reason, None

    def check_terminal(self, pose: np.ndarray, nearest: float) -> bool:
        """Contact or arrival (as in training, a collision ends the goal; ``navigation.goal_end``);
        True if it stopped. ``nearest``: the nearest cleaned range (``clean_ranges(...).min()``), m.
        """
        if self.state != NavState.NAVIGATING or self.goal is None:
            return False
        distance = math.hypot(self.goal[0] - pose[0], self.goal[1] - pose[1])
        contact = self.contact_distance > 0 and nearest < self.contact_distance
        end = goal_end(distance, contact, self.spec)
        if end is SubgoalEnd.COLLISION:
            self.fail(f"contact: obstacle at {nearest:.2f} m")
            self.counts["contacts"] += 1
            return True
        if end is SubgoalEnd.ARRIVED:
            self.state, self.reason, self.subgoal = NavState.ARRIVED, f"{distance:.2f} m", None
            self.counts["arrivals"] += 1
            return True
        return False

    def end_subgoal(self, pose: np.ndarray, now: float) -> SubgoalEnd | None:
        """Why the current subgoal is over (reached, rotated, timed_out, abandoned: the pose
        jumped far from it), or None if not; an ended subgoal is cleared and counted."""
        outcome = self.subgoal_outcome(pose, now)
        if outcome is not None:
            self.counts[outcome] += 1
            self.subgoal = None
        return outcome

    def subgoal_outcome(self, pose: np.ndarray, now: float) -> SubgoalEnd | None:
        """What :meth:`end_subgoal` would say, without ending anything (``navigation.subgoal_end``;
        in lockstep ``now - started`` counts LL ticks, as in training)."""
        sg = self.subgoal
        if sg is None or sg.action == GOAL_ACTION:
            return None  # DWA drives to the goal itself: it ends with the goal, never before
        return subgoal_end(
            rotation=sg.rotation is not None,
            distance=math.hypot(sg.xy[0] - pose[0], sg.xy[1] - pose[1]),
            turned=sg.rotated,
            elapsed_s=now - sg.started,
            spec=self.spec,
            far_m=self.far_subgoal_m,
        )

    def start_subgoal(self, subgoal: ActiveSubgoal) -> None:
        self.subgoal = self.last_subgoal = subgoal
        self.counts["decisions"] += 1
        self.counts[f"{subgoal.kind}_decisions"] += 1


def odom_pose(odom: Odometry) -> np.ndarray:
    """(x, y, yaw) of an odometry message, float64: what the navigation rules take."""
    return np.array([odom.x, odom.y, odom.yaw], dtype=np.float64)

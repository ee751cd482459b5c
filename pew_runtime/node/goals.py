"""Goal intake: ``goal_pose`` messages -> the navigator's goal in the odometry frame.

Repeats of the same goal are recognised, goals in another frame wait for (and then follow) their
transform, and in lockstep a goal waits for the step it belongs to. A goal that cannot be brought
to the odometry frame yet stops the robot (the previous goal is dropped, not driven on), and a
new odometry time line (a driver or bridge restarted, odometry reset) drops the goal: the robot
stops, diagnostics say why, and the next goal that arrives after it is taken.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from pew_runtime.contract.navigation import TIME_EPS_S
from pew_runtime.node.inputs import Sample, Stream
from pew_runtime.node.navigator import Navigator, NavState
from pew_runtime.node.tf_buffer import TfBuffer
from pew_runtime.wire.types import GoalPose
from pew_runtime.wire.validate import name


class GoalIntake:
    """Take new goals from ``stream`` into ``nav`` (counting repeats and TF waits in ``counts``)."""

    def __init__(
        self,
        stream: Stream[GoalPose],
        tf: TfBuffer | None,
        odom_frame: str,
        nav: Navigator,
        counts: dict[str, int],
        sim: bool,
        odom: Stream[Any] | None = None,
    ) -> None:
        """``odom``: the odometry stream whose new time lines drop the goal."""
        self._stream, self._tf, self._odom_frame = stream, tf, odom_frame
        self._odom = odom
        self._odom_lines = 0
        self.nav, self._counts, self.sim = nav, counts, sim
        self._seq = 0
        self._key: tuple[float, float, float, str] | None = None
        # The goal waiting for its transform (counted once, however often it is re-sent).
        self._waiting: tuple[float, float, float, str] | None = None
        self.frame = ""  # the frame the current goal was given in
        self._raw = (0.0, 0.0)  # its position there
        self.problem = ""  # why the newest goal is not taken yet ('' if it is)
        self.scan_order = 0  # lockstep: arrival index of the scan the current step answers

    def poll(self, now: float | None = None) -> bool:
        """Take a new goal_pose (caller holds the runtime's lock); a new goal replaces the old one.

        A goal is new when its stamp or position changes: the sim bridge re-sends the
        episode's goal every second (with its original stamp) for runtimes started late, and
        a repeat must not restart navigation or throw away the current subgoal.

        In lockstep a goal is taken from the first step stamped after it: the bridge sends an
        episode's goal just before a scan with the goal's stamp, and zenoh keeps no order
        across keys, so at that scan's step the goal may or may not have arrived; one step
        later it has (the bridge waited for that step's answer). Which step takes the goal is
        then the same in every run. A goal stamped after ``now`` waits as well: a reset can land
        while the last scan of the previous episode is being answered, and taking the goal then
        would plan the new episode's first subgoal from the old episode's pose.
        """
        odom = self._odom
        if odom is not None and odom.time_lines != self._odom_lines:
            self._odom_lines, start = odom.time_lines, odom.line_start_order
            self.clear(
                "odometry started a new time line (its driver or the bridge restarted, or its "
                "clock stepped): goal dropped, waiting for a new one",
                keep=lambda g: g.order > start,
            )
        goal = self._stream.latest()
        if goal is None or goal.seq == self._seq:
            self._follow_frame()
            return False
        if self.sim and now is not None and goal.value.stamp > now - TIME_EPS_S:
            return False  # its own step or later: the next step after its stamp takes it
        if self.sim and goal.order > self.scan_order:
            return False  # arrived after this step's scan: the next step takes it
        key = (goal.value.stamp, goal.value.x, goal.value.y, goal.value.frame_id)
        if key == self._key:
            self._seq = goal.seq
            self._counts["goal_repeats"] += 1
            return False
        xy = self._in_odom(goal.value)
        if xy is None:
            # Not consumed: every tick tries again, so the goal is taken the moment its
            # transform appears. Counted once per goal.
            if self._waiting != key:  # (a repeat of the same goal is the same goal)
                self._waiting = key
                self._counts["goals_waiting_for_tf"] += 1
                if self.nav.goal is not None:
                    # A new goal was asked for: driving on to the old one would go where
                    # nobody asks any more. Stop until this one can be taken.
                    self.nav.clear(self.problem)
                    self.frame = ""
            return False
        self._seq, self._key, self.problem = goal.seq, key, ""
        self._waiting = None
        self.frame = goal.value.frame_id
        self._raw = (goal.value.x, goal.value.y)
        self.nav.set_goal(xy)
        return True

    def clear(self, reason: str, keep: Callable[[Sample[GoalPose]], bool]) -> None:
        """Drop the goal (``Navigator.clear``) with ``reason``; the newest goal message counts
        as taken unless ``keep(sample)`` says it belongs to the new time line."""
        self._counts["goals_dropped"] += 1
        self.nav.clear(reason)
        self.frame, self._key, self._waiting = "", None, None
        latest = self._stream.latest()
        if latest is not None and not keep(latest):
            self._seq = latest.seq

    def _in_odom(self, goal: GoalPose) -> np.ndarray | None:
        """The goal in the odometry frame, through TF if it was given in another frame; None
        (and the reason in ``problem``) while no transform links the two."""
        odom = self._odom_frame
        if goal.frame_id in ("", odom):
            return np.array([goal.x, goal.y])
        tf = self._tf
        pose = None if tf is None else tf.lookup(odom, goal.frame_id)
        if pose is None:
            self.problem = (
                f"goal in frame {name(goal.frame_id)}: no transform to {odom!r} yet; waiting for tf"
            )
            return None
        return np.array(pose.apply(goal.x, goal.y))

    def _follow_frame(self) -> None:
        """A goal given in a frame that moves against odom (map -> odom, as localisation
        corrects drift) follows it: the same map point, at the newest transform."""
        if self.frame in ("", self._odom_frame) or self.nav.goal is None:
            return
        if self.nav.state != NavState.NAVIGATING or self._tf is None:
            return
        pose = self._tf.lookup(self._odom_frame, self.frame)
        if pose is not None:
            self.nav.goal[:] = pose.apply(*self._raw)

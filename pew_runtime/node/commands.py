"""The runtime's wheel commands: ``cmd_wheels`` (JointState) and/or ``cmd_vel`` (Twist or
TwistStamped), in order, and nothing at all after the final zero (:meth:`close`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.contract.spec import Spec
from pew_runtime.node.config import NavigationConfig
from pew_runtime.node.loops import TimeSource
from pew_runtime.wire.types import EncodeError, Message, Twist, TwistStamped, WheelCommand

ZERO = (0.0, 0.0)  # wheel speeds of a stop


class Outputs(Protocol):
    def put(self, topic: str, msg: Message) -> None: ...

    def close(self) -> None: ...


class CommandOutput:
    """Publish wheel commands to ``outputs``, counting them in ``counts``."""

    def __init__(
        self,
        outputs: Outputs,
        spec: Spec,
        nav: NavigationConfig,
        counts: dict[str, int],
        clock: TimeSource,
        sim: bool,
    ) -> None:
        self._outputs, self._spec, self._nav, self._counts = outputs, spec, nav, counts
        self._clock, self._sim = clock, sim
        self._lock = threading.Lock()  # cmd_wheels order, and nothing after the final zero
        self.closed = False
        self.last_time = clock.now()  # when the last command went out (the stall watchdog)
        self.good_stamp = 0.0  # the newest stamp a command carried (lockstep's fallback)
        # The stamp of the scan being answered (set by the LL tick and by each lockstep step):
        # a stop from outside the tick (a fault, the watchdog, the final zero) answers it too.
        self.answer_stamp = 0.0

    def close(self) -> None:
        """From now on nothing reaches the wheels (call after the final zero)."""
        with self._lock:
            self.closed = True

    def publish(self, stamp: float, wheels: tuple[float, float]) -> None:
        """``cmd_wheels`` and/or ``cmd_vel`` (as configured) for wheel speeds (rad/s)."""
        left, right = wheels
        with self._lock:
            if self.closed:
                return  # after the final zero nothing else may reach the wheels
            nav = self._nav
            if nav.cmd_wheels:
                stamp = self._put_stamped(
                    "cmd_wheels", lambda t: WheelCommand(stamp=t, left=left, right=right), stamp
                )
            if nav.cmd_vel != "off":
                # Zero wheels give exactly 0.0 here too, so every stop zeroes cmd_vel as well.
                v, w = (float(x) for x in wheels_to_body(np.array([left, right]), self._spec))
                if nav.cmd_vel == "twist":
                    self._outputs.put("cmd_vel", Twist(vx=v, wz=w))
                else:
                    frame = nav.cmd_vel_frame

                    def twist(t: float) -> TwistStamped:
                        return TwistStamped(stamp=t, vx=v, wz=w, frame_id=frame)

                    self._put_stamped("cmd_vel", twist, stamp)
            self.last_time = self._clock.now()
            self._counts["commands"] += 1
            self._counts["zero_commands"] += left == 0.0 and right == 0.0

    def publish_zero(self) -> None:
        """A stop, answering :attr:`answer_stamp`."""
        self.publish(self.answer_stamp, ZERO)

    def _put_stamped(self, topic: str, make: Callable[[float], Message], stamp: float) -> float:
        """Publish ``make(stamp)``; returns the stamp it went out with. A stamp no Time can carry
        (inputs refuse those, but no command, and above all no zero, may ever depend on an
        input's stamp) is replaced by our own clock: the last good stamp in lockstep."""
        try:
            self._outputs.put(topic, make(stamp))
            self.good_stamp = stamp
            return stamp
        except EncodeError:
            self._counts["unencodable_stamps"] += 1
            fallback = self.good_stamp if self._sim else time.time()
            self._outputs.put(topic, make(fallback))
            return fallback

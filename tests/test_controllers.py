import math

import numpy as np
import pytest

from pew_runtime.controllers import RotationTask, body_to_wheels, wheels_to_body
from pew_runtime.spec import DEFAULT_SPEC


def test_body_wheel_round_trip():
    wheels = body_to_wheels(0.3, -0.7, DEFAULT_SPEC)
    np.testing.assert_allclose(wheels_to_body(wheels, DEFAULT_SPEC), [0.3, -0.7])
    left, right = body_to_wheels(0.0, 1.0, DEFAULT_SPEC)
    assert left == pytest.approx(-right) and right > 0  # CCW: right wheel forward


@pytest.mark.parametrize("relative", [math.pi / 7, -3 * math.pi / 7, math.pi, -math.pi])
def test_rotation_task_reaches_target_with_ideal_kinematics(relative):
    dt, yaw = DEFAULT_SPEC.control.ll_period_s, 0.3
    task = RotationTask(yaw, relative, DEFAULT_SPEC)
    turned = 0.0
    ticks = 0
    for ticks in range(1, 201):  # noqa: B007  (the count is the result)
        wheels, done = task.command(yaw)
        if done:
            break
        _, w = wheels_to_body(wheels, DEFAULT_SPEC)
        yaw = (yaw + w * dt + math.pi) % (2 * math.pi) - math.pi
        turned += w * dt
    assert done, "rotation did not finish"
    assert turned == pytest.approx(relative, abs=DEFAULT_SPEC.control.rotation_tolerance_rad + 0.01)
    assert ticks < 60  # a half turn takes a few seconds, not a crawl

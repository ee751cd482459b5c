import math

import numpy as np
import pytest

from pew_runtime.contract.controllers import RotationTask, body_to_wheels, wheels_to_body
from pew_runtime.contract.spec import DEFAULT_SPEC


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


def test_the_scalar_fast_paths_equal_the_array_maths():
    """``wrap_angle`` and ``body_to_wheels`` take a shortcut for one float (the per-tick rotation
    controller); it must give the array path's numbers bit for bit, signed zeros included."""
    from pew_runtime.contract.observation import wrap_angle

    rng = np.random.default_rng(0)
    angles = np.concatenate(
        [rng.uniform(-50, 50, 20000), [math.pi, -math.pi, 0.0, -0.0, 3 * math.pi, 1e-300]]
    )
    scalar = np.array([wrap_angle(float(a)) for a in angles])
    assert np.array_equal(scalar, wrap_angle(angles))
    assert np.array_equal(np.signbit(scalar), np.signbit(wrap_angle(angles)))
    v, w = rng.normal(0, 1, 500), rng.normal(0, 3, 500)
    pairs = zip(v, w, strict=True)
    each = np.array([body_to_wheels(float(a), float(b), DEFAULT_SPEC) for a, b in pairs])
    assert np.array_equal(each, body_to_wheels(v, w, DEFAULT_SPEC))

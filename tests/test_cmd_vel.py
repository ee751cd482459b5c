"""cmd_vel output (Twist / TwistStamped / off, beside or instead of cmd_wheels): the body velocity
of every wheel command, zero on every stop path; a fake robot over loopback zenoh that drives
from TwistStamped alone, as a Jazzy diff_drive_controller does.

Every zenoh session here obeys the network rule (multicast off, 127.0.0.1 only).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
import zenoh
from helpers import OPEN_ROOM, SPEC, MemoryOutputs, fake_runtime, nonzero, stub_models, wait_until

from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.node import run_cli
from pew_runtime.node.config import ConfigError, RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    LatestValue,
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import GoalPose, Image, Odometry, Scan, Twist, TwistStamped

pytestmark = pytest.mark.timeout(60)


def nav_config(**nav: object) -> RuntimeConfig:
    cfg = RuntimeConfig()
    return dataclasses.replace(cfg, navigation=dataclasses.replace(cfg.navigation, **nav))


def test_twist_stamped_round_trips_and_matches_rosbags() -> None:
    msg = TwistStamped(stamp=12.5, vx=0.25, wz=-0.7, frame_id="base_link")
    data = encode(msg)
    assert decode(TwistStamped, data) == msg
    from rosbags.typesys import Stores, get_typestore

    ros = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(data, "geometry_msgs/msg/TwistStamped")
    assert (ros.header.stamp.sec, ros.header.stamp.nanosec) == (12, 500_000_000)
    assert ros.twist.linear.x == 0.25 and ros.twist.angular.z == -0.7


def feed(rt: Runtime, t: float, x: float, ranges: np.ndarray = OPEN_ROOM) -> None:
    rt.inputs.odom.offer(Odometry(t, x, 0.0, 0.0))
    rt.inputs.scan.offer(Scan.for_spec(t, ranges, SPEC))
    rt.inputs.image.offer(Image(t, np.zeros((128, 128, 3), np.uint8)))


@pytest.mark.parametrize("mode", ["twist", "twist-stamped"])
def test_cmd_vel_follows_every_wheel_command_and_is_zero_on_every_stop(mode: str) -> None:
    clock = FakeClock()
    rt, out = fake_runtime(clock, nav_config(cmd_vel=mode))
    kind = Twist if mode == "twist" else TwistStamped
    rt.inputs.goal.offer(GoalPose(0.0, 1.0, 0.0))
    feed(rt, 0.0, 0.0)
    rt.pew_tick(0.0)
    rt.hl_tick(0.0)
    rt.ll_tick(0.0)  # driving: the stub LL says (3, 3) rad/s
    feed(rt, 0.1, 0.8)
    rt.ll_tick(0.1)  # arrival -> zero
    assert rt.state() == NavState.ARRIVED
    rt.inputs.goal.offer(GoalPose(0.2, 5.0, 0.0))
    close = OPEN_ROOM.copy()
    close[100] = 0.1
    feed(rt, 0.2, 0.8, close)
    rt.ll_tick(0.2)  # contact -> zero
    assert rt.state() == NavState.FAILED
    clock.advance(2.0)
    rt.ll_tick(clock.now())  # stale inputs -> zero
    rt.watchdog_tick(clock.now() + 1.0)  # a stalled LL -> zero
    rt.faults.fault("ll", RuntimeError("boom"), stop_robot=True)  # an LL error -> zero
    rt.stop()  # the final zero
    wheels = [m for m, _ in out.of("cmd_wheels")]
    vels = [m for m, _ in out.of("cmd_vel")]
    assert len(vels) == len(wheels) >= 7 and all(type(v) is kind for v in vels)
    for w, v in zip(wheels, vels, strict=True):
        body = wheels_to_body(np.array([w.left, w.right]), SPEC)
        assert (v.vx, v.wz) == (float(body[0]), float(body[1]))
        assert (v.vx == 0.0 and v.wz == 0.0) == (not nonzero(w))
        if kind is TwistStamped:
            assert v.stamp == w.stamp and v.frame_id == "base_link"
    assert nonzero(wheels[0]) and vels[0].vx == pytest.approx(3.0 * SPEC.robot.wheel_radius)
    assert all(v.vx == 0.0 and v.wz == 0.0 for v in vels[1:])
    # The last message of all is the zero velocity (after the zero wheels).
    assert out.sent[-1][0] == "cmd_vel" and out.sent[-2][0] == "cmd_wheels"


def test_cmd_wheels_off_publishes_cmd_vel_alone_and_off_publishes_none() -> None:
    clock = FakeClock()
    rt, out = fake_runtime(clock, nav_config(cmd_vel="twist-stamped", cmd_wheels=False))
    feed(rt, 0.0, 0.0)
    rt.ll_tick(0.0)
    rt.stop()
    assert not out.of("cmd_wheels") and len(out.of("cmd_vel")) == 2
    rt, out = fake_runtime(clock, RuntimeConfig())
    feed(rt, 0.0, 0.0)
    rt.ll_tick(0.0)
    assert out.of("cmd_wheels") and not out.of("cmd_vel")  # the default: cmd_wheels only
    with pytest.raises(ConfigError, match=r"navigation\.cmd_vel must be one of"):
        nav_config(cmd_vel="twisted")
    with pytest.raises(ConfigError, match="nothing would drive the robot"):
        nav_config(cmd_wheels=False)


def test_cli_cmd_vel_option_overrides_the_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_cli.main(["--print-config", "--cmd-vel", "twist-stamped", "--no-cmd-wheels"]) == 0
    text = capsys.readouterr().out
    assert 'cmd_vel = "twist-stamped"' in text and "cmd_wheels = false" in text
    assert run_cli.main(["--print-config", "--cmd-vel", "sideways"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert run_cli.main(["--print-config", "--cmd-vel", "off", "--no-cmd-wheels"]) == 2
    assert "nothing would drive the robot" in capsys.readouterr().err


class TwistRobot:
    """A diff-drive robot over zenoh that obeys TwistStamped on cmd_vel only (no JointState
    subscriber), publishing scans at 10 Hz and odometry at 50 Hz."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        k = keys(ns)
        self.pubs = {n: Publisher(session, getattr(k, n)) for n in ("scan", "odom", "goal")}
        self.cmd = LatestValue(session, k.cmd_vel, TwistStamped)
        self.pose = np.zeros(3)
        self.heard: list[TwistStamped] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        dt, k, t0 = 0.02, 0, time.monotonic()
        while not self._stop.wait(max(0.0, t0 + k * dt - time.monotonic())):
            latest = self.cmd.latest()
            v, w = (latest.value.vx, latest.value.wz) if latest else (0.0, 0.0)
            x, y, yaw = self.pose
            self.pose = np.array(
                [x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw + w * dt]
            )
            stamp = round(k * dt, 6)
            self.pubs["odom"].put(Odometry(stamp, *self.pose, vx=v, wz=w))
            if k % 5 == 0:
                self.pubs["scan"].put(Scan.for_spec(stamp, OPEN_ROOM, SPEC))
            k += 1

    def __enter__(self) -> TwistRobot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2)


def test_a_twist_stamped_robot_drives_over_zenoh_and_gets_zero_last() -> None:
    port = free_loopback_port()
    ns = f"v{port}"
    robot_conf = zenoh_config(listen=bridge_listen(port), connect=[])
    rt_conf = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])
    assert check_network_rule(robot_conf) == [] and check_network_rule(rt_conf) == []
    cfg = nav_config(cmd_vel="twist-stamped", cmd_wheels=False)
    cfg = dataclasses.replace(cfg, namespace=ns)
    # The stub HL picks rotation subgoals here (an LL that outputs (3, 3) would drive through
    # walls in a test with no walls): the robot must turn, through cmd_vel alone.
    # The Lidar + Target set (no PEW): this robot has no camera.
    stubs = stub_models(action=SPEC.subgoals.n_grid)
    models = {"hl-lidar": stubs["hl"], "ll": stubs["ll"]}
    k = keys(ns)
    with open_session(robot_conf) as robot_session:
        heard: list[tuple[str, bytes]] = []
        wheels_sub = robot_session.declare_subscriber(
            k.cmd_wheels, lambda s: heard.append(("cmd_wheels", s.payload.to_bytes()))
        )
        vel_sub = robot_session.declare_subscriber(
            k.cmd_vel, lambda s: heard.append(("cmd_vel", s.payload.to_bytes()))
        )
        with open_session(rt_conf) as session, TwistRobot(robot_session, ns) as robot:
            rt = zenoh_runtime(session, models, SPEC, cfg)
            with rt:
                assert wait_until(lambda: rt.inputs.odom.valid and robot.cmd.latest(), 10)
                goal = GoalPose(stamp=time.time(), x=4.0, y=1.0)
                assert wait_until(lambda: robot.pubs["goal"].put(goal) or rt.inputs.goal.valid)
                assert wait_until(lambda: abs(robot.pose[2]) > 0.2, 10), "never turned"

            def stop_heard() -> bool:  # the stop's zero: nothing is published after it
                vels = [b for t, b in heard if t == "cmd_vel"]
                last = decode(TwistStamped, vels[-1]) if vels else None
                return last is not None and last.vx == 0.0 and last.wz == 0.0

            assert wait_until(stop_heard)
        wheels_sub.undeclare()
        vel_sub.undeclare()
    assert not [t for t, _ in heard if t == "cmd_wheels"]
    vels = [decode(TwistStamped, b) for t, b in heard if t == "cmd_vel"]
    assert any(v.wz != 0.0 for v in vels)
    assert vels[-1].vx == 0.0 and vels[-1].wz == 0.0  # the stop's zero came last


def test_a_runtime_stopped_before_it_started_still_zeroes_both_outputs() -> None:
    clock = FakeClock()
    cfg = nav_config(cmd_vel="twist")
    rt = Runtime(stub_models(), Inputs.create(SPEC, cfg, clock), MemoryOutputs(clock), SPEC, cfg)
    rt.stop()
    assert [t for t, _, _ in rt.outputs.sent] == ["cmd_wheels", "cmd_vel"]

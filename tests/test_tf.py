"""TF: the planar buffer (pew_runtime.node.tf_buffer), goals in ``map`` through ``map -> odom``
(refused
with the reason until the transform appears, then following it), the lidar's mount from
``tf_static``, and all of it from a fake robot over loopback zenoh."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from helpers import OPEN_ROOM, SPEC, fake_runtime, stub_models, wait_until

from pew_runtime.node.config import ConfigError, RuntimeConfig, SensorsConfig, TfConfig
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.navigator import NavState
from pew_runtime.node.tf_buffer import Pose2D, TfBuffer
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import GoalPose, Odometry, Scan, TFMessage, Transform

pytestmark = pytest.mark.timeout(60)


def tf(stamp: float, parent: str, child: str, x: float, y: float, yaw: float) -> Transform:
    return Transform(stamp, parent, child, x=x, y=y, yaw=yaw)


def test_lookup_composes_and_inverts_along_the_tree() -> None:
    buf = TfBuffer()
    buf.add([tf(1.0, "map", "odom", 2.0, 1.0, math.pi / 2)], static=False)
    buf.add([tf(1.0, "odom", "base_link", 1.0, 0.0, 0.0)], static=False)
    buf.add([tf(0.0, "base_link", "base_scan", -0.1, 0.0, math.pi)], static=True)
    # odom's origin is at (2, 1) in map, turned 90 degrees: odom (1, 0) is map (2, 2).
    base = buf.lookup("map", "base_link")
    assert (base.x, base.y, base.yaw) == pytest.approx((2.0, 2.0, math.pi / 2))
    inv = buf.lookup("odom", "map")
    assert inv.apply(2.0, 2.0) == pytest.approx((1.0, 0.0))
    scan_in_map = buf.lookup("/map", "base_scan")  # a leading slash is the same frame
    assert (scan_in_map.x, scan_in_map.y) == pytest.approx((2.0, 1.9))
    assert buf.lookup("base_link", "base_scan") == Pose2D(-0.1, 0.0, -math.pi)
    assert buf.lookup("map", "camera") is None  # no such frame
    assert buf.static_pose("base_link", "base_scan") == Pose2D(-0.1, 0.0, -math.pi)
    assert buf.static_pose("map", "base_scan") is None  # through moving links: not a mount


def test_moving_transforms_interpolate_and_age_out() -> None:
    buf = TfBuffer(buffer_s=1.0)
    buf.add([tf(1.0, "map", "odom", 0.0, 0.0, 0.0)], static=False)
    buf.add([tf(2.0, "map", "odom", 1.0, 0.0, 0.2)], static=False)
    mid = buf.lookup("map", "odom", stamp=1.5)
    assert (mid.x, mid.yaw) == pytest.approx((0.5, 0.1))
    assert buf.lookup("map", "odom").x == 1.0  # no stamp: the newest
    buf.add([tf(1.8, "map", "odom", 9.0, 0.0, 0.0)], static=False)  # late: ignored
    assert buf.lookup("map", "odom").x == 1.0
    buf.add([tf(3.5, "map", "odom", 2.0, 0.0, 0.0)], static=False)
    assert buf.lookup("map", "odom", stamp=1.5) is None  # aged out of the 1 s buffer
    buf.add([tf(1.0, "map", "map", 0, 0, 0), tf(1.0, "a", "b", math.nan, 0, 0)], static=False)
    buf.offer_bytes(b"\x00\x01\x00\x00garbage", static=False)
    counts = buf.counts()
    assert counts["invalid"] == 2 and counts["undecodable"] == 1
    assert buf.last_problem.startswith("undecodable")


def test_a_map_goal_waits_for_its_transform_then_follows_it() -> None:
    clock = FakeClock()
    rt, _ = fake_runtime(clock)

    def feed(t: float) -> None:
        rt.inputs.odom.offer(Odometry(t, 0.0, 0.0, 0.0))
        rt.inputs.scan.offer(Scan.for_spec(t, OPEN_ROOM, SPEC))

    feed(0.0)
    rt.inputs.goal.offer(GoalPose(0.0, 3.0, 0.0, frame_id="map"))
    rt.ll_tick(0.0)
    snap = rt.snapshot()
    assert snap["navigation"]["state"] == "idle"
    assert "no transform to 'odom' yet" in snap["navigation"]["reason"]
    assert snap["counts"]["goals_waiting_for_tf"] == 1
    diag = rt.diagnostics_message()
    nav = next(s for s in diag.status if s.name.endswith("navigation"))
    assert "waiting for tf" in nav.values["goal_problem"]
    rt.ll_tick(0.0)
    assert rt.snapshot()["counts"]["goals_waiting_for_tf"] == 1  # counted once per goal
    # The transform appears: map's origin is odom (1, 0), turned 90 degrees.
    rt.inputs.tf.add([tf(0.1, "map", "odom", 1.0, 0.0, math.pi / 2)], static=False)
    feed(0.1)
    rt.ll_tick(0.1)
    assert rt.state() == NavState.NAVIGATING
    odom_in_map = rt.inputs.tf.lookup("odom", "map")
    np.testing.assert_allclose(rt.nav.goal, odom_in_map.apply(3.0, 0.0))
    assert rt.snapshot()["navigation"]["goal_problem"] == ""
    # Localisation moves map -> odom by 0.5 m: the goal (a map point) moves with it.
    rt.inputs.tf.add([tf(0.2, "map", "odom", 1.5, 0.0, math.pi / 2)], static=False)
    feed(0.2)
    rt.ll_tick(0.2)
    np.testing.assert_allclose(rt.nav.goal, rt.inputs.tf.lookup("odom", "map").apply(3.0, 0.0))
    assert rt.snapshot()["navigation"]["goals"] == 1  # the same goal, not a new one


def test_with_tf_off_a_map_goal_is_refused_with_the_reason() -> None:
    cfg = dataclasses.replace(RuntimeConfig(), tf=TfConfig(enabled=False))
    rt, _ = fake_runtime(FakeClock(), cfg)
    rt.inputs.goal.offer(GoalPose(0.0, 3.0, 0.0, frame_id="map"))
    assert rt.inputs.goal.invalid == 1 and "(tf off)" in rt.inputs.goal.last_problem


def test_the_lidar_mount_comes_from_tf_static() -> None:
    rt, _ = fake_runtime(FakeClock())
    ranges = OPEN_ROOM.copy()
    ranges[180] = 1.0  # straight ahead of the lidar
    scan = dataclasses.replace(Scan.for_spec(0.0, ranges, SPEC), frame_id="base_scan")
    rt.inputs.scan.offer(scan)
    # No mount known yet: refused, never read as if the lidar sat centred and unturned.
    assert rt.inputs.scan.latest() is None and rt.inputs.scan.invalid == 1
    assert "no tf_static to the scan's frame 'base_scan'" in rt.inputs.scan.last_problem
    # Mounted backwards: the lidar's "ahead" is behind the robot.
    rt.inputs.tf.add([tf(0.0, "base_link", "base_scan", 0.0, 0.0, math.pi)], static=True)
    rt.inputs.scan.offer(dataclasses.replace(scan, stamp=0.1))
    got = rt.inputs.scan.latest().value.ranges
    assert got[0] == np.float32(1.0) and got[180] == np.float32(3.0)


def test_a_robot_without_tf_sets_its_mount_in_the_config() -> None:
    cfg = dataclasses.replace(RuntimeConfig(), sensors=SensorsConfig(mount="config"))
    rt, _ = fake_runtime(FakeClock(), cfg)
    scan = dataclasses.replace(Scan.for_spec(0.0, OPEN_ROOM, SPEC), frame_id="laser")
    rt.inputs.scan.offer(scan)  # centred and unturned, as the config says (all zero)
    assert rt.inputs.scan.valid == 1, rt.inputs.scan.last_problem
    in_base = Scan.for_spec(0.1, OPEN_ROOM, SPEC)  # base_link: no mount needed in any mode
    rt2, _ = fake_runtime(FakeClock())
    rt2.inputs.scan.offer(in_base)
    assert rt2.inputs.scan.valid == 1, rt2.inputs.scan.last_problem
    with pytest.raises(ConfigError, match=r"sensors\.mount must be one of"):
        SensorsConfig(mount="guess")


def test_a_robot_sending_map_goals_and_tf_over_zenoh() -> None:
    port = free_loopback_port()
    ns = f"tf{port}"
    robot_conf = zenoh_config(listen=bridge_listen(port), connect=[])
    rt_conf = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])
    assert check_network_rule(robot_conf) == [] and check_network_rule(rt_conf) == []
    cfg = RuntimeConfig(namespace=ns)
    stubs = stub_models(action=SPEC.subgoals.n_grid)
    models = {"hl-lidar": stubs["hl"], "ll": stubs["ll"]}
    k = keys(ns)
    with open_session(robot_conf) as robot, open_session(rt_conf) as session:
        pubs = {n: Publisher(robot, getattr(k, n)) for n in ("scan", "odom", "goal", "tf")}
        static = Publisher(robot, k.tf_static)
        with zenoh_runtime(session, models, SPEC, cfg) as rt:
            goal = GoalPose(stamp=1.0, x=2.0, y=1.0, frame_id="map")
            t0 = time.monotonic()
            while time.monotonic() - t0 < 10 and rt.state() != NavState.NAVIGATING:
                t = round(time.monotonic() - t0, 3)
                pubs["odom"].put(Odometry(t, 0.0, 0.0, 0.0))
                pubs["scan"].put(
                    dataclasses.replace(Scan.for_spec(t, OPEN_ROOM, SPEC), frame_id="laser")
                )
                pubs["goal"].put(goal)
                if t > 0.5:  # localisation comes up after the goal was sent
                    pubs["tf"].put(TFMessage([tf(t, "map", "odom", -1.0, 0.5, 0.0)]))
                    static.put(TFMessage([tf(0.0, "base_link", "laser", 0.1, 0.0, 0.0)]))
                time.sleep(0.05)  # a 20 Hz robot
            snap = rt.snapshot()
            assert rt.state() == NavState.NAVIGATING, snap["navigation"]
            np.testing.assert_allclose(rt.nav.goal, [3.0, 0.5])  # map (2, 1) in odom
            assert snap["counts"]["goals_waiting_for_tf"] == 1
            assert snap["tf"]["frames"] == 2 and snap["tf"]["invalid"] == 0
            assert wait_until(lambda: rt.inputs.scan.latest() is not None)
            mount = rt.inputs.scan._adapt.mount_for("laser")
            assert (mount.x, mount.y, mount.yaw) == (0.1, 0.0, 0.0)


@pytest.mark.parametrize("layout", ["bridge", "rmw_zenoh"])
def test_a_static_mount_published_before_the_runtime_started_reaches_it(layout: str) -> None:
    """robot_state_publisher sends tf_static once; zenoh-bridge-ros2dds and rmw_zenoh keep it
    in an AdvancedPublisher cache (transient local). A runtime started afterwards still learns
    the lidar's mount, where a plain late subscriber hears nothing."""
    import zenoh.ext as zenoh_ext

    from pew_runtime.wire.codec import encode
    from pew_runtime.wire.rmw_zenoh import data_key

    port, domain = free_loopback_port(), 4
    ns = f"late{port}"
    cfg = RuntimeConfig(namespace=ns)
    cfg = dataclasses.replace(
        cfg,
        zenoh=dataclasses.replace(
            cfg.zenoh, connect=(f"tcp/127.0.0.1:{port}",), key_layout=layout, domain_id=domain
        ),
    )
    key = keys(ns).tf_static
    if layout == "rmw_zenoh":
        key = data_key(domain, f"/{key}", "tf2_msgs/msg/TFMessage")
    stubs = stub_models(action=SPEC.subgoals.n_grid)
    models = {"hl-lidar": stubs["hl"], "ll": stubs["ll"]}
    mount = TFMessage([tf(0.0, "base_link", "laser", -0.04, 0.0, math.pi / 2)])  # a TurtleBot4
    robot_conf = zenoh_config(listen=bridge_listen(port), connect=[])
    robot_conf.insert_json5("timestamping/enabled", "true")  # as rmw_zenoh's default config
    with open_session(robot_conf) as robot:
        latched = zenoh_ext.declare_advanced_publisher(
            robot, key, cache=zenoh_ext.CacheConfig(1), publisher_detection=True
        )
        latched.put(encode(mount))  # once, before anyone listens
        with open_session(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            plain: list[bytes] = []
            sub = session.declare_subscriber(key, lambda s: plain.append(s.payload.to_bytes()))
            with zenoh_runtime(session, models, SPEC, cfg) as rt:
                assert wait_until(
                    lambda: rt.inputs.tf.static_pose("base_link", "laser") is not None, 10
                ), "the cached tf_static never arrived"
                pose = rt.inputs.tf.static_pose("base_link", "laser")
            sub.undeclare()
        latched.undeclare()
    assert (pose.x, pose.y) == pytest.approx((-0.04, 0.0)) and pose.yaw == pytest.approx(
        math.pi / 2
    )
    assert plain == []  # what the runtime would have had with a plain subscriber

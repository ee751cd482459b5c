"""Other lidars and cameras brought to the spec's (pew_runtime.node.sensor_adapt), topic remaps,
and a
TurtleBot3-like robot over loopback zenoh: LDS-01 scans (0..2pi, 360 beams, 0 for no return) on
``base_scan`` and 640x480 bgr8 images on ``camera/color/image_raw``.

Every zenoh session here obeys the network rule (multicast off, 127.0.0.1 only).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
from helpers import SPEC, StubModel, fake_runtime, stub_models, wait_until
from hypothesis import given, settings
from hypothesis import strategies as st

from pew_runtime.node.config import ConfigError, RuntimeConfig, SensorsConfig, TopicsConfig
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.sensor_adapt import AdaptError, ImageAdapter, Mount, ScanAdapter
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
from pew_runtime.wire.types import GoalPose, Image, Odometry, Scan

pytestmark = pytest.mark.timeout(60)
LIDAR = SPEC.lidar


def room(theta: np.ndarray, ox: float = 0.0, oy: float = 0.0) -> np.ndarray:
    """Distance from (ox, oy) along ``theta`` to the walls of the box [-2, 3] x [-1.5, 2.5]."""
    c, s = np.cos(theta), np.sin(theta)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (3.0 - ox) / c, np.where(c < 0, (-2.0 - ox) / c, np.inf))
        ty = np.where(s > 0, (2.5 - oy) / s, np.where(s < 0, (-1.5 - oy) / s, np.inf))
    return np.minimum(tx, ty).astype(np.float32)


def spec_angles() -> np.ndarray:
    return LIDAR.angle_min + LIDAR.angle_increment * np.arange(LIDAR.beams)


def sensor_scan(n: int, angle_min: float, inc: float, ranges: np.ndarray, **kw: float) -> Scan:
    return Scan(
        stamp=1.0,
        ranges=np.asarray(ranges, np.float32),
        angle_min=angle_min,
        angle_increment=inc,
        range_min=kw.get("range_min", 0.12),
        range_max=kw.get("range_max", 12.0),
        frame_id="base_link",
    )


def test_a_scan_in_the_spec_layout_passes_through_untouched() -> None:
    scan = Scan.for_spec(0.5, room(spec_angles()), SPEC)
    assert ScanAdapter(LIDAR)(scan) is scan


@pytest.mark.parametrize(
    ("name", "n", "angle_min", "inc"),
    [
        ("turtlebot3 lds-01, 0..2pi", 360, 0.0, 2 * math.pi / 360),
        ("rplidar, ~1150 beams", 1147, -math.pi, 2 * math.pi / 1147),
        ("clockwise lidar", 720, math.pi, -2 * math.pi / 720),
        ("sparse lidar, 180 beams", 180, 0.3, 2 * math.pi / 180),
    ],
)
def test_full_circle_lidars_resample_to_the_spec_beams(
    name: str, n: int, angle_min: float, inc: float
) -> None:
    theta = angle_min + inc * np.arange(n)
    out = ScanAdapter(LIDAR)(sensor_scan(n, angle_min, inc, room(theta)))
    assert len(out.ranges) == LIDAR.beams and out.angle_min == pytest.approx(LIDAR.angle_min)
    truth = room(spec_angles())
    # Each spec beam is the nearest reading within its own half-degree (or, for the sparse
    # lidar, the neighbouring beam's): within the room's change over one sensor beam.
    step = max(abs(inc), LIDAR.angle_increment)
    tolerance = truth * step * 4.0 + 1e-3
    assert np.all(np.abs(out.ranges - truth) <= tolerance), name
    assert np.isfinite(out.ranges).all()


def test_a_270_degree_lidar_is_no_return_where_it_does_not_look() -> None:
    n, a0, inc = 1081, -0.75 * math.pi, math.radians(0.25)  # Hokuyo UTM-30LX
    theta = a0 + inc * np.arange(n)
    out = ScanAdapter(LIDAR)(sensor_scan(n, a0, inc, room(theta), range_max=30.0))
    phi = spec_angles()
    behind = np.abs(phi) > 0.75 * math.pi + inc
    inside = np.abs(phi) < 0.75 * math.pi - inc
    assert np.all(np.isinf(out.ranges[behind])) and behind.sum() >= 85
    assert np.all(np.isfinite(out.ranges[inside]))
    np.testing.assert_allclose(out.ranges[inside], room(phi[inside]), rtol=0.02, atol=1e-3)


def test_a_bin_takes_the_nearest_return_and_invalid_readings_are_no_return() -> None:
    n, inc = 1440, 2 * math.pi / 1440  # four sensor beams per spec beam
    ranges = np.full(n, 3.0, np.float32)
    ranges[4 * 200 + 1] = 0.7  # a thin pole seen by one beam of four
    ranges[4 * 10 : 4 * 10 + 4] = 0.0  # LDS-style "no return" (below range_min)
    ranges[4 * 20 : 4 * 20 + 4] = np.nan
    ranges[4 * 30 : 4 * 30 + 4] = 40.0  # beyond range_max
    ranges[4 * 40] = -np.inf  # REP 117: too close to measure
    # Sensor beams 4k..4k+3 point within half a spec beam of spec beam k (none on the edge).
    out = ScanAdapter(LIDAR)(sensor_scan(n, -math.pi - 1.5 * inc, inc, ranges)).ranges
    assert out[200] == np.float32(0.7)
    assert np.isinf(out[10]) and out[10] > 0 and np.isinf(out[20]) and np.isinf(out[30])
    assert out[40] == -np.inf
    assert np.count_nonzero(out == np.float32(3.0)) == LIDAR.beams - 5


def test_mount_yaw_and_offset_move_returns_into_base_link() -> None:
    n, inc = 360, 2 * math.pi / 360
    theta = -math.pi + inc * np.arange(n)
    # A lidar mounted backwards: what it sees at its 0 is behind the robot.
    backwards = ScanAdapter(LIDAR, Mount(yaw=math.pi))
    out = backwards(sensor_scan(n, -math.pi, inc, room(theta + math.pi)))
    np.testing.assert_allclose(out.ranges, room(spec_angles()), rtol=0.02)
    # A lidar 0.1 m ahead of the centre and 0.05 m left sees the room from there; adapted, the
    # ranges are the room seen from the centre.
    ahead = ScanAdapter(LIDAR, Mount(x=0.1, y=0.05))
    out = ahead(sensor_scan(2 * n, -math.pi, inc / 2, room(theta_fine := -math.pi + inc / 2 *
                np.arange(2 * n), 0.1, 0.05)))  # fmt: skip
    assert len(theta_fine) == 720
    truth = room(spec_angles())
    looked = np.isfinite(out.ranges)
    assert looked.mean() > 0.97  # a few spec beams between projected returns are left empty
    np.testing.assert_allclose(out.ranges[looked], truth[looked], rtol=0.03, atol=0.01)


def test_scans_that_cannot_be_adapted_are_refused_with_the_reason() -> None:
    adapter = ScanAdapter(LIDAR)
    ones = np.ones(10, np.float32)
    with pytest.raises(AdaptError, match="angle_increment 0"):
        adapter(sensor_scan(10, 0.0, 0.0, ones))
    with pytest.raises(AdaptError, match="more than a full turn"):
        adapter(sensor_scan(10, 0.0, 1.0, ones))
    clock = FakeClock()
    rt, _ = fake_runtime(clock)
    rt.inputs.scan.offer(sensor_scan(10, 0.0, 0.0, ones))
    assert rt.inputs.scan.invalid == 1 and rt.inputs.scan.valid == 0
    assert rt.inputs.scan.last_problem.startswith("cannot adapt: ")
    rt.inputs.scan.offer(sensor_scan(360, 0.0, 2 * math.pi / 360, np.full(360, np.nan)))
    assert "every beam is NaN" in rt.inputs.scan.last_problem  # adapted, but a dead sensor
    # With adaptation off the old, strict check is back.
    cfg = dataclasses.replace(RuntimeConfig(), sensors=SensorsConfig(adapt=False))
    strict, _ = fake_runtime(clock, cfg)
    strict.inputs.scan.offer(sensor_scan(360, 0.0, 2 * math.pi / 360, np.ones(360)))
    assert "angle_min" in strict.inputs.scan.last_problem
    with pytest.raises(ConfigError, match=r"need sensors\.adapt"):
        SensorsConfig(adapt=False, lidar_x=0.1)


# ----------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------

CAM = SPEC.camera


def test_images_of_other_encodings_and_sizes_become_the_spec_rgb8() -> None:
    adapter = ImageAdapter(CAM)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
    same = Image(0.0, rgb)
    assert adapter.rgb(same) is rgb or np.shares_memory(adapter.rgb(same), rgb)
    np.testing.assert_array_equal(adapter.rgb(Image(0.0, rgb[:, :, ::-1].copy(), "bgr8")), rgb)
    rgba = np.concatenate([rgb, np.full((128, 128, 1), 7, np.uint8)], axis=2)
    np.testing.assert_array_equal(adapter.rgb(Image(0.0, rgba, "rgba8")), rgb)
    bgra = np.concatenate([rgb[:, :, ::-1], np.full((128, 128, 1), 7, np.uint8)], axis=2)
    np.testing.assert_array_equal(adapter.rgb(Image(0.0, bgra, "bgra8")), rgb)
    # 4:3 at 512x384: the centre 384x384 is kept and each output pixel averages 3x3 pixels.
    big = rng.integers(0, 256, (384, 512, 3), dtype=np.uint8)
    want = big[:, 64:448].reshape(128, 3, 128, 3, 3).astype(np.float64).mean(axis=(1, 3))
    got = adapter.rgb(Image(0.0, big[:, :, ::-1].copy(), "bgr8"))
    assert got.shape == (128, 128, 3) and got.dtype == np.uint8
    assert np.abs(got.astype(np.float64) - want).max() <= 0.5 + 1e-6
    # 640x480 (non-integer factor 3.75): the shape, and a flat image stays flat.
    flat = np.full((480, 640, 3), (10, 120, 250), np.uint8)
    np.testing.assert_array_equal(adapter.rgb(Image(0.0, flat)), np.full((128, 128, 3),
                                  (10, 120, 250), np.uint8))  # fmt: skip
    # Smaller than the spec: nearest neighbour, each pixel repeated.
    small = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(
        adapter.rgb(Image(0.0, small)), small.repeat(2, axis=0).repeat(2, axis=1)
    )


def test_images_that_cannot_be_adapted_are_refused_with_the_reason() -> None:
    adapter = ImageAdapter(CAM)
    mono = Image(0.0, np.zeros((128, 128, 1), np.uint8), "mono8")
    assert "has no colour" in adapter.problems(mono)[0]
    assert "no defined channel order" in adapter.problems(Image(0.0, np.zeros((4, 4, 3),
                                                               np.uint8), "8UC3"))[0]  # fmt: skip
    assert "empty" in adapter.problems(Image(0.0, np.zeros((0, 640, 3), np.uint8)))[0]
    with pytest.raises(AdaptError, match="no colour"):
        adapter.rgb(mono)
    rt, _ = fake_runtime(FakeClock())
    rt.inputs.image.offer(mono)
    assert rt.inputs.image.invalid == 1 and "no colour" in rt.inputs.image.last_problem


# ----------------------------------------------------------------------------------------------
# Remaps
# ----------------------------------------------------------------------------------------------


def test_topic_remaps_relative_and_absolute() -> None:
    topics = TopicsConfig(scan="base_scan", image="camera/color/image_raw", clock="/clock")
    cfg = dataclasses.replace(RuntimeConfig(namespace="tb3"), topics=topics)
    k = cfg.keys()
    assert (k.scan, k.image, k.clock, k.odom) == (
        "tb3/base_scan",
        "tb3/camera/color/image_raw",
        "clock",
        "tb3/odom",
    )
    assert keys("", {"scan": "/scan"}).scan == "scan"
    for bad in ("scan*", "a//b", "1scan", "/"):
        with pytest.raises(ConfigError, match=r"topics\.scan"):
            TopicsConfig(scan=bad)
    with pytest.raises(ValueError, match="unknown topic"):
        keys("r", {"lidar": "x"})


# ----------------------------------------------------------------------------------------------
# A TurtleBot3-like robot over loopback zenoh
# ----------------------------------------------------------------------------------------------


class TurtleBot3:
    """LDS-01 scans (0..2pi, 360 beams, 0.0 where nothing came back) on ``base_scan``, 640x480
    bgr8 images on ``camera/color/image_raw``, odometry at 50 Hz, standing still."""

    def __init__(self, session, ns: str) -> None:
        k = keys(ns, {"scan": "base_scan", "image": "camera/color/image_raw"})
        self.pubs = {
            n: Publisher(session, getattr(k, n)) for n in ("scan", "odom", "image", "goal")
        }
        inc = 2 * math.pi / 360
        self.ranges = room(inc * np.arange(360))
        self.ranges[::17] = 0.0  # no return
        self.frame = np.zeros((480, 640, 3), np.uint8)
        self.frame[:, :, 0] = 200  # blue in bgr8
        self.frame[:, :, 2] = 30  # red
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        dt, k, t0 = 0.02, 0, time.monotonic()
        while not self._stop.wait(max(0.0, t0 + k * dt - time.monotonic())):
            stamp = round(k * dt, 6)
            self.pubs["odom"].put(Odometry(stamp, 0.0, 0.0, 0.0))
            if k % 5 == 0:
                scan = sensor_scan(360, 0.0, 2 * math.pi / 360, self.ranges)
                self.pubs["scan"].put(dataclasses.replace(scan, stamp=stamp))
            if k % 10 == 0:
                self.pubs["image"].put(Image(stamp, self.frame, "bgr8"))
            k += 1

    def __enter__(self) -> TurtleBot3:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2)


def test_a_turtlebot3_layout_robot_is_understood_over_zenoh() -> None:
    port = free_loopback_port()
    ns = f"tb{port}"
    robot_conf = zenoh_config(listen=bridge_listen(port), connect=[])
    rt_conf = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])
    assert check_network_rule(robot_conf) == [] and check_network_rule(rt_conf) == []
    topics = TopicsConfig(scan="base_scan", image="camera/color/image_raw")
    cfg = dataclasses.replace(RuntimeConfig(namespace=ns), topics=topics)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    models = stub_models()

    def pew(rgb: np.ndarray, occupancy: np.ndarray) -> dict[str, np.ndarray]:
        seen.append((rgb.copy(), occupancy.copy()))
        return {"pew": np.full((1, 9, 5), 0.5, np.float32)}

    models["pew"] = StubModel(pew)
    with open_session(robot_conf) as robot_session, TurtleBot3(robot_session, ns) as robot:
        with open_session(rt_conf) as session, zenoh_runtime(session, models, SPEC, cfg) as rt:
            goal = GoalPose(stamp=time.time(), x=2.0, y=0.0)
            assert wait_until(lambda: robot.pubs["goal"].put(goal) or rt.inputs.goal.valid, 10)
            assert wait_until(lambda: len(seen) >= 2 and models["hl"].calls >= 1, 10)
            snap = rt.snapshot()
    assert snap["inputs"]["scan"]["valid"] >= 2 and snap["inputs"]["scan"]["invalid"] == 0
    assert snap["inputs"]["image"]["valid"] >= 2 and snap["inputs"]["image"]["invalid"] == 0
    rgb, occupancy = seen[-1]
    assert rgb.shape == (1, 128, 128, 3)
    assert (rgb[0, 0, 0] == (30, 0, 200)).all()  # bgr8 -> rgb8
    assert occupancy.shape == (1, 128, 128) and 0 < occupancy.mean() < 1
    latest = rt.inputs.scan.latest().value
    assert len(latest.ranges) == LIDAR.beams
    # Sensor beam 1 (1 degree left, spec beam 181) sees the wall 3 m ahead; beam 0 (straight
    # ahead, spec beam 180) sent 0.0, the LDS's "no return".
    assert latest.ranges[181] == pytest.approx(3.0 / math.cos(math.radians(1)), abs=1e-4)
    assert latest.ranges[180] == np.inf


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(0, 3000),
    angle_min=st.floats(-10.0, 10.0),
    inc=st.one_of(st.floats(-0.1, 0.1), st.sampled_from([0.0, math.nan, math.inf])),
    fill=st.sampled_from([0.0, 0.5, 3.0, 50.0, math.nan, math.inf, -math.inf, -1.0]),
    mount=st.sampled_from([Mount(), Mount(yaw=1.0), Mount(x=0.2, y=-0.1, yaw=-2.0)]),
)
def test_any_layout_adapts_to_the_spec_beams_or_says_why(
    n: int, angle_min: float, inc: float, fill: float, mount: Mount
) -> None:
    ranges = np.full(n, fill, np.float32)
    if n:
        ranges[:: max(1, n // 7)] = 2.0
    try:
        out = ScanAdapter(LIDAR, mount)(sensor_scan(n, angle_min, inc, ranges))
    except AdaptError as exc:
        assert str(exc)
        return
    assert len(out.ranges) == LIDAR.beams and out.ranges.dtype == np.float32
    assert not np.isnan(out.ranges).any()
    finite = out.ranges[np.isfinite(out.ranges)]
    assert np.all(finite >= 0) and np.all(finite <= 12.0 + 0.3)


# ------------------------------------------------------------------------------------------
# What each driver's readings mean: REP 117 plus the conventions real lidar drivers use


def _lds(n: int, ranges: np.ndarray, range_min: float) -> Scan:
    return sensor_scan(n, 0.0, 2 * math.pi / n, ranges, range_min=range_min, range_max=8.0)


def test_lds_zero_readings_are_no_return_not_an_obstacle_at_0_m() -> None:
    """LDS-01 (hls_lfcd_lds_driver, range_min 0.12) and LDS-02 (ld08_driver, range_min 0.0)
    report an empty beam as 0.0; LDS-02 also as NaN, with a beam count that varies."""
    for n, range_min in ((360, 0.12), (453, 0.0), (449, 0.0)):
        theta = 2 * math.pi / n * np.arange(n)
        ranges = room(theta).astype(np.float32)
        ranges[: n // 4] = 0.0  # a quarter of the turn sees nothing
        ranges[n // 2 : n // 2 + 10] = np.nan
        out = ScanAdapter(LIDAR)(_lds(n, ranges, range_min))
        assert len(out.ranges) == LIDAR.beams
        assert np.nanmin(out.ranges) > 0.5, (n, range_min)  # no 0 m obstacle anywhere
        assert np.isinf(out.ranges).sum() >= LIDAR.beams // 4 - 2
    # in the spec's own layout too (no resampling): 0.0 becomes no return, the rest is kept
    spec_like = Scan.for_spec(0.5, room(spec_angles()).astype(np.float32), SPEC)
    spec_like.range_min = 0.0
    spec_like.ranges[:30] = 0.0
    out = ScanAdapter(LIDAR)(spec_like)
    assert np.isinf(out.ranges[:30]).all()
    np.testing.assert_array_equal(out.ranges[30:], spec_like.ranges[30:])


def test_minus_inf_is_too_close_and_stays_an_obstacle() -> None:
    ranges = room(spec_angles()).astype(np.float32)
    ranges[:5] = -np.inf
    out = ScanAdapter(LIDAR)(Scan.for_spec(0.5, ranges, SPEC))
    assert (out.ranges[:5] == -np.inf).all()


def test_rplidar_inf_readings_resample_as_no_return() -> None:
    n = 1947  # an RPLIDAR S2 sweep: angle_min -pi, inf where nothing returned
    theta = -math.pi + 2 * math.pi / n * np.arange(n)
    ranges = room(theta).astype(np.float32)
    ranges[::7] = np.inf
    out = ScanAdapter(LIDAR)(sensor_scan(n, -math.pi, 2 * math.pi / n, ranges, range_min=0.15))
    assert np.isfinite(out.ranges).all()  # each spec beam has a neighbouring return


def test_open_space_is_a_valid_scan_and_a_dead_lidar_is_not() -> None:
    """Nothing within range (every beam +inf, or 0.0 from an LDS) is open space: the runtime
    takes it. Every beam NaN measured nothing: refused, so the watchdog stops the robot."""
    clock = FakeClock()
    rt, _ = fake_runtime(clock)
    open_space = Scan.for_spec(1.0, np.full(LIDAR.beams, np.inf, np.float32), SPEC)
    rt.inputs.scan.offer(open_space)
    assert rt.inputs.scan.valid == 1, rt.inputs.scan.last_problem
    rt.inputs.scan.offer(dataclasses.replace(_lds(360, np.zeros(360, np.float32), 0.0), stamp=1.1))
    assert rt.inputs.scan.valid == 2, rt.inputs.scan.last_problem
    rt.inputs.scan.offer(
        dataclasses.replace(_lds(360, np.full(360, np.nan, np.float32), 0.0), stamp=1.2)
    )
    assert rt.inputs.scan.invalid == 1 and "every beam is NaN" in rt.inputs.scan.last_problem
    strict, _ = fake_runtime(
        clock, dataclasses.replace(RuntimeConfig(), sensors=SensorsConfig(adapt=False))
    )
    lds_zeros = Scan.for_spec(1.0, np.zeros(LIDAR.beams, np.float32), SPEC)
    lds_zeros.range_min = 0.0
    strict.inputs.scan.offer(lds_zeros)  # strict layout, same reading semantics
    assert strict.inputs.scan.valid == 1, strict.inputs.scan.last_problem

"""The pybullet simulator: drives like a diff drive, senses the world, and is deterministic."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("pybullet")

from pew_runtime.contract.spec import DEFAULT_SPEC, LidarSpec, RobotSpec, Spec
from sim_bridge.bridge.pybullet_sim import OdometryNoise, PybulletSim, SimOdometry
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.floorplan import Box, World
from sim_bridge.worlds.ros_map import world_from_masks

ROBOT = DEFAULT_SPEC.robot
LIDAR = DEFAULT_SPEC.lidar
WALL = 0.1
RED = (0.9, 0.1, 0.1)


def room() -> World:
    """6 x 4 m room of four 0.1 m walls and a red box in its lower right."""
    w, h = 6.0, 4.0
    return World(
        "room",
        None,
        (w, h),
        (
            Box(w / 2, WALL / 2, w / 2, WALL / 2),
            Box(w / 2, h - WALL / 2, w / 2, WALL / 2),
            Box(WALL / 2, h / 2, WALL / 2, h / 2),
            Box(w - WALL / 2, h / 2, WALL / 2, h / 2),
            Box(4.5, 1.0, 0.3, 0.2, height=0.8, color=RED, kind="furniture"),
        ),
    )


@pytest.fixture
def sim() -> Iterator[PybulletSim]:
    with PybulletSim(room()) as s:
        yield s


def drive(sim: PybulletSim, left: float, right: float, seconds: float) -> None:
    sim.set_wheel_speeds(left, right)
    for _ in range(round(seconds / 0.1)):
        sim.step(0.1)


def test_equal_wheel_speeds_drive_straight(sim: PybulletSim) -> None:
    sim.reset((1.0, 2.0, 0.0))
    w, seconds = 10.0, 2.0
    drive(sim, w, w, seconds)
    x, y, yaw = sim.pose()
    expected = ROBOT.wheel_radius * w * seconds
    assert x - 1.0 == pytest.approx(expected, rel=0.1)
    assert abs(y - 2.0) < 0.01 and abs(yaw) < 0.01


def test_opposite_wheel_speeds_turn_in_place(sim: PybulletSim) -> None:
    sim.reset((3.0, 2.0, 0.0))
    w, seconds = 5.0, 1.0
    drive(sim, -w, w, seconds)
    x, y, yaw = sim.pose()
    expected = 2.0 * ROBOT.wheel_radius * w / ROBOT.wheel_separation * seconds
    assert yaw == pytest.approx(expected, rel=0.1)
    assert math.hypot(x - 3.0, y - 2.0) < 0.02


def test_the_wheels_carry_the_weight_so_a_step_command_is_followed_within_a_period(
    sim: PybulletSim,
) -> None:
    """Regression: with casters touching the floor they carried 84 % of the weight, the wheels
    slipped and the body took 0.21 s (straight) to 0.53 s (turning) to reach 63 % of a full
    speed step: not the robot the policies are trained for (docs/training.md)."""
    bc = sim.client
    sim.reset((3.0, 2.0, 0.0))
    sim.step(0.5)
    mass = sum(bc.getDynamicsInfo(sim.robot, j)[0] for j in range(-1, bc.getNumJoints(sim.robot)))
    on = {sim._left: 0.0, sim._right: 0.0}
    for contact in bc.getContactPoints(bodyA=sim.robot):
        if contact[3] in on:
            on[contact[3]] += contact[9]
    assert sum(on.values()) > 0.9 * mass * 9.81, on
    for left, right in (
        (ROBOT.max_wheel_speed,) * 2,
        (-ROBOT.max_wheel_speed, ROBOT.max_wheel_speed),
    ):
        sim.reset((3.0, 2.0, 0.0))
        sim.step(0.5)
        sim.set_wheel_speeds(left, right)
        sim.step(DEFAULT_SPEC.control.ll_period_s)
        odo = sim.odometry()
        v = ROBOT.wheel_radius * (left + right) / 2
        w = ROBOT.wheel_radius * (right - left) / ROBOT.wheel_separation
        reached = odo.vx / v if v else odo.wz / w
        assert reached > 0.63, (left, right, reached)


def test_wheel_speeds_are_clipped(sim: PybulletSim) -> None:
    sim.reset((1.0, 2.0, 0.0))
    drive(sim, 100.0, 100.0, 0.5)
    assert sim.odometry().wheel_left == pytest.approx(ROBOT.max_wheel_speed, rel=0.02)


def test_driving_into_a_wall_collides_on_time(sim: PybulletSim) -> None:
    sim.reset((3.0, 2.0, 0.0))
    gap = 6.0 - WALL - ROBOT.body_radius - 3.0  # to the right wall's inner face
    expected = gap / ROBOT.max_linear_speed
    sim.set_wheel_speeds(ROBOT.max_wheel_speed, ROBOT.max_wheel_speed)
    start = sim.time
    while not sim.in_collision():
        assert sim.time - start < expected + 1.0, "no collision reported"
        sim.step(0.1)
    assert sim.time - start == pytest.approx(expected, abs=0.5)


def test_no_collision_in_open_space_and_floor_does_not_count(sim: PybulletSim) -> None:
    sim.reset((3.0, 2.0, 0.0))
    drive(sim, 0.0, 0.0, 0.5)  # resting on the floor is contact, but not a collision
    assert not sim.in_collision()


def test_scan_shape_dtype_and_wall_distances(sim: PybulletSim) -> None:
    sim.reset((3.0, 2.0, 0.0))
    ranges = sim.scan()
    assert ranges.shape == (LIDAR.beams,) and ranges.dtype == np.float32
    back, right, forward, left = ranges[0], ranges[90], ranges[180], ranges[270]
    np.testing.assert_allclose([back, right, forward, left], [2.9, 1.9, 2.9, 1.9], atol=0.005)
    assert np.all(np.isfinite(ranges)) and np.all(ranges >= LIDAR.range_min)


def test_scan_turns_with_the_robot(sim: PybulletSim) -> None:
    sim.reset((3.0, 2.0, math.pi / 2))
    ranges = sim.scan()
    assert ranges[180] == pytest.approx(1.9, abs=0.005)  # forward is now +y


def test_camera_shape_dtype_and_sees_the_red_box(sim: PybulletSim) -> None:
    sim.reset((3.0, 1.0, 0.0))  # the red box is 1.2 m straight ahead
    image = sim.camera()
    assert image.shape == (DEFAULT_SPEC.camera.height, DEFAULT_SPEC.camera.width, 3)
    assert image.dtype == np.uint8
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 1
    centre = image[60:68, 60:68].astype(int).mean(axis=(0, 1))
    assert centre[0] > 1.5 * centre[1] and centre[0] > 1.5 * centre[2], centre


def test_odometry_is_ground_truth_without_noise(sim: PybulletSim) -> None:
    sim.reset((1.0, 2.0, 0.0))
    drive(sim, 8.0, 8.0, 1.0)
    odom = sim.odometry()
    assert isinstance(odom, SimOdometry)
    assert (odom.x, odom.y, odom.yaw) == sim.pose()
    assert odom.vx == pytest.approx(ROBOT.wheel_radius * 8.0, rel=0.02)
    assert abs(odom.vy) < 0.01 and abs(odom.wz) < 0.01
    assert odom.wheel_left == pytest.approx(8.0, rel=0.02)
    assert odom.stamp == pytest.approx(sim.time)


def _run(seed: int, odom_noise: float = 0.0) -> list[tuple[float, ...]]:
    out = []
    with PybulletSim(room(), seed=seed, odom_noise=odom_noise) as sim:
        sim.reset((1.5, 1.5, 0.3))
        for k in range(15):
            sim.set_wheel_speeds(6.0 + k % 3, 9.0 - k % 4)
            sim.step(0.1)
            odom = sim.odometry()
            out.append((*sim.pose(), odom.x, odom.yaw))
    return out


def test_same_seed_and_commands_give_the_same_run() -> None:
    assert _run(seed=3, odom_noise=0.01) == _run(seed=3, odom_noise=0.01)


def test_odometry_noise_depends_on_the_seed_but_physics_does_not() -> None:
    a, b = np.array(_run(seed=1, odom_noise=0.01)), np.array(_run(seed=2, odom_noise=0.01))
    np.testing.assert_array_equal(a[:, :3], b[:, :3])
    assert not np.array_equal(a[:, 3:], b[:, 3:])


def test_time_advances_in_physics_steps_and_survives_reset(sim: PybulletSim) -> None:
    sim.step(0.1)
    sim.step(0.1)
    assert sim.time == pytest.approx(0.2)
    sim.reset((1.0, 1.0, 0.0))
    assert sim.time == pytest.approx(0.2)


def test_a_200_box_world_is_all_there() -> None:
    """Every box where the world puts it (the build's time is benchmarks/bench_sim_geometry's
    figure)."""
    pillars = tuple(
        Box(0.5 + 0.5 * (i % 20), 0.5 + 0.5 * (i // 20), 0.05, 0.05, yaw=0.01 * i, height=1.0)
        for i in range(200)
    )
    world = World("pillars", None, (11.0, 6.0), pillars)
    with PybulletSim(world, geometry="boxes") as sim:
        bc = sim.client
        frames = []  # every box's world pose, base first, whichever body it landed in
        for body in sim.world_bodies:
            frames.append(bc.getBasePositionAndOrientation(body))
            frames += [bc.getLinkState(body, j)[4:6] for j in range(bc.getNumJoints(body))]
        got = [(*pos[:2], bc.getEulerFromQuaternion(orn)[2]) for pos, orn in frames]
        np.testing.assert_allclose(got, [(b.cx, b.cy, b.yaw) for b in pillars], atol=1e-6)
        sim.reset((pillars[-1].cx, pillars[-1].cy + 0.5, 0.0))  # above the last pillar
        yaw = pillars[-1].yaw  # a vertical line through a turned square's centre meets it at:
        reach = 0.05 / max(abs(math.cos(yaw)), abs(math.sin(yaw)))
        assert sim.scan()[90] == pytest.approx(0.5 - reach, abs=0.002)  # beam straight down


def _cluttered_room() -> World:
    """A 5 x 4 m walled room of 5 cm cells, two staircase walls (as a turned wall is scanned)
    and 60 random 1-3 cell blobs: about 200 boxes."""
    rng = np.random.default_rng(3)
    occupied = np.zeros((80, 100), dtype=bool)
    occupied[:2], occupied[-2:], occupied[:, :2], occupied[:, -2:] = True, True, True, True
    for k in range(60):  # staircases at about 34 degrees, two cells thick
        occupied[10 + k, 15 + int(k * 1.5) : 17 + int(k * 1.5)] = True
        occupied[10 + k, 45 + int(k * 0.7) : 47 + int(k * 0.7)] = True
    for r, c in rng.integers(6, 74, size=(60, 2)):
        occupied[r : r + rng.integers(1, 4), c : c + rng.integers(1, 4)] = True
    return world_from_masks(occupied, np.zeros_like(occupied), 0.05, "cluttered")


def test_a_many_box_world_is_built_as_meshes_that_sense_and_touch_like_boxes() -> None:
    world = _cluttered_room()
    assert len(world.boxes) > 128
    backend = GridWorldBackend.from_world(world)
    rng = np.random.default_rng(0)
    with PybulletSim(world) as mesh, PybulletSim(world, geometry="boxes") as boxes:
        assert (mesh.geometry, boxes.geometry) == ("mesh", "boxes")
        assert len(mesh.world_bodies) < len(boxes.world_bodies)
        near = far = 0
        while near < 20 or far < 10:
            pose = (rng.uniform(0.3, 4.7), rng.uniform(0.3, 3.7), rng.uniform(-3.0, 3.0))
            xy = np.array([pose[:2]])
            if backend.collides(xy, margin=0.0)[0]:
                continue
            mesh.reset(pose)
            boxes.reset(pose)
            if backend.collides(xy, margin=0.02)[0]:  # 0-2 cm from an obstacle
                near += 1
                clear = not backend.collides(xy, margin=0.006)[0]
                # Beyond the contact tolerance (5 mm) neither touches; within 4 mm both do.
                if clear or backend.collides(xy, margin=0.004)[0]:
                    assert mesh.in_collision() == boxes.in_collision() == (not clear)
                continue
            far += 1
            truth = backend.cast(np.array(pose), source="boxes")
            # Same faces, same shading: at most a few edge pixels of a split face differ.
            assert np.mean(np.any(mesh.camera() != boxes.camera(), axis=2)) < 1e-3
            for scan in (mesh.scan(), boxes.scan()):
                close = np.isclose(scan, truth, atol=1e-3) | (np.isinf(scan) & np.isinf(truth))
                assert close.mean() >= 0.98  # a ray may slip through a crack between two cells


def test_an_unknown_geometry_is_refused() -> None:
    with pytest.raises(ValueError, match="geometry must be one of"):
        PybulletSim(room(), geometry="voxels")


def test_spec_that_does_not_match_the_urdf_is_refused() -> None:
    spec = dataclasses.replace(Spec(), robot=RobotSpec(body_radius=0.2))
    with pytest.raises(ValueError, match="body_radius"):
        PybulletSim(room(), spec)


def test_lidar_below_the_body_top_is_refused() -> None:
    spec = dataclasses.replace(Spec(), lidar=LidarSpec(mount_height=0.15))
    with pytest.raises(ValueError, match="mount_height"):
        PybulletSim(room(), spec)


def test_close_is_idempotent_and_a_closed_sim_refuses_work() -> None:
    sim = PybulletSim(room())
    sim.close()
    sim.close()
    with pytest.raises(RuntimeError, match="closed"):
        sim.scan()


def test_an_episodes_odometry_noise_is_the_same_whatever_came_before() -> None:
    """The noise stream restarts at each placement (seeded by the seed and the placement count),
    so an episode's noisy odometry does not depend on how many messages the bridge sent while
    it idled before the reset."""

    def episode(idle_draws: int) -> np.ndarray:
        noise = OdometryNoise(seed=3, std=0.05)
        noise.restart()  # the bridge's first placement (its home pose)
        for _ in range(idle_draws):
            noise.apply(np.zeros(8))
        noise.restart()  # the episode's reset
        return np.stack([noise.apply(np.zeros(8)) for _ in range(5)])

    np.testing.assert_array_equal(episode(0), episode(37))
    assert np.abs(episode(0)).max() > 0  # it is noise, not zeros
    assert np.all(np.abs(episode(0)[:, 2]) <= np.pi)  # yaw stays wrapped

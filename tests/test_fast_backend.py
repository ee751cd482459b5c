"""The fast training backend: lidar parity with pybullet, exact collision, exact kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.grid.fast_backend import GridWorldBackend
from sim_bridge.worlds.floorplan import Box, World, rasterize

pybullet = pytest.importorskip("pybullet")
from sim_bridge.bridge.pybullet_sim import PybulletSim  # noqa: E402

WALL = 0.1
ROBOT = DEFAULT_SPEC.robot
LIDAR = DEFAULT_SPEC.lidar
# Beams next to a depth jump (corners, box edges, grazing walls) are where a 5 cm grid and
# exact geometry legitimately disagree by more than a cell; parity is asserted on the rest.
EDGE_JUMP_M = 0.15

# Off-grid faces on purpose (a rotated table, a cabinet and a wall stub between cell edges),
# so the raster really is up to half a cell off.
FURNITURE = (
    Box(4.4, 1.1, 0.35, 0.2, yaw=0.5, height=0.8, color=(0.8, 0.2, 0.2), kind="furniture"),
    Box(1.52, 3.03, 0.23, 0.27, height=0.6, color=(0.2, 0.3, 0.8), kind="furniture"),
    Box(2.0, 0.6, 0.04, 0.5, height=1.0, color=(0.5, 0.5, 0.4)),
)


def room(open_right: bool = False) -> World:
    """6 x 4 m room with 0.1 m walls (faces on cell boundaries) and two pieces of furniture."""
    w, h = 6.0, 4.0
    walls = [
        Box(w / 2, WALL / 2, w / 2, WALL / 2),
        Box(w / 2, h - WALL / 2, w / 2, WALL / 2),
        Box(WALL / 2, h / 2, WALL / 2, h / 2),
    ]
    if not open_right:
        walls.append(Box(w - WALL / 2, h / 2, WALL / 2, h / 2))
    return World("room-open" if open_right else "room", None, (w, h), (*walls, *FURNITURE))


POSES = [(3.0, 2.0, 0.0), (1.0, 1.0, 0.7), (2.6, 2.9, -2.2), (5.3, 0.6, 2.9), (3.5, 1.6, 1.3)]


def _no_jump(ranges: np.ndarray) -> np.ndarray:
    finite = np.where(np.isinf(ranges), 1e3, ranges)
    left = np.abs(finite - np.roll(finite, 1))  # the scan wraps round at 360 deg
    right = np.abs(finite - np.roll(finite, -1))
    return (left < EDGE_JUMP_M) & (right < EDGE_JUMP_M)


def stable_beams(*scans: np.ndarray) -> np.ndarray:
    """Beams whose neighbours read within EDGE_JUMP_M of them in every one of ``scans``: a
    corner the grid cuts short moves a depth edge by a beam or two, which is not an error."""
    return np.logical_and.reduce([_no_jump(s) for s in scans])


def agree(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    both_inf = np.isinf(a) & np.isinf(b)
    with np.errstate(invalid="ignore"):
        return both_inf | (np.abs(a - b) <= tol)


def pybullet_scans(world: World) -> tuple[np.ndarray, np.ndarray]:
    """(poses, scans) from pybullet at POSES; poses are the settled ground truth."""
    poses, scans = [], []
    with PybulletSim(world) as sim:
        for pose in POSES:
            sim.reset(pose)
            poses.append(sim.pose())
            scans.append(sim.scan())
    return np.asarray(poses), np.stack(scans)


@pytest.fixture(scope="module")
def closed() -> tuple[World, np.ndarray, np.ndarray]:
    world = room()
    return (world, *pybullet_scans(world))


@pytest.fixture(scope="module")
def opened() -> tuple[World, np.ndarray, np.ndarray]:
    world = room(open_right=True)
    return (world, *pybullet_scans(world))


# ----------------------------------------------------------------------------------- lidar
@pytest.mark.parametrize("source, tol, min_fraction", [("grid", 0.1, 0.95), ("boxes", 0.01, 0.99)])
def test_lidar_matches_pybullet(closed, source: str, tol: float, min_fraction: float) -> None:
    world, poses, reference = closed
    fast = GridWorldBackend.from_world(world).cast(poses, source=source)
    assert fast.shape == reference.shape == (len(POSES), LIDAR.beams)
    for pose, ref, got in zip(poses, reference, fast, strict=True):
        keep = stable_beams(ref, got)
        fraction = agree(got[keep], ref[keep], tol).mean()
        finite = keep & np.isfinite(ref) & np.isfinite(got)
        error = np.abs(got[finite] - ref[finite])
        print(
            f"{source} pose {np.round(pose, 2)}: {fraction:.1%} of {keep.sum()} stable beams "
            f"within {tol} m; |error| median {np.median(error):.4f} max {error.max():.4f} m"
        )
        assert keep.sum() > 0.8 * LIDAR.beams
        assert fraction >= min_fraction, f"{source}: only {fraction:.1%} within {tol} m at {pose}"


def test_grid_lidar_error_is_within_half_a_cell_on_walls(closed) -> None:
    """Faces on cell boundaries rasterise exactly, so head-on wall beams are exact."""
    world, _, _ = closed
    backend = GridWorldBackend.from_world(world)
    ranges = backend.cast(np.array([3.0, 2.0, 0.0]))
    assert ranges.shape == (LIDAR.beams,) and ranges.dtype == np.float32
    forward, left, back, right = ranges[180], ranges[270], ranges[0], ranges[90]
    np.testing.assert_allclose([forward, left, back, right], [2.9, 1.9, 2.9, 1.9], atol=1e-4)


def test_no_hit_beams_are_inf_in_both_backends(opened) -> None:
    world, poses, reference = opened
    backend = GridWorldBackend.from_world(world)
    assert np.isinf(reference).sum() > 20, "the open side should leave beams without a return"
    for source in ("grid", "boxes"):
        fast = backend.cast(poses, source=source)
        for ref, got in zip(reference, fast, strict=True):
            keep = stable_beams(ref, got)
            assert np.array_equal(np.isinf(got[keep]), np.isinf(ref[keep])), source


def test_boxes_below_the_lidar_plane_are_invisible_to_pybullet_and_the_box_source() -> None:
    """A 0.15 m box is under the 0.25 m lidar plane; the grid, being 2D, still sees it."""
    low = Box(4.0, 2.0, 0.2, 0.2, height=0.15, kind="furniture")
    world = World("low", None, (6.0, 4.0), (*room().boxes[:4], low))
    with PybulletSim(world) as sim:
        sim.reset((3.0, 2.0, 0.0))
        reference = sim.scan()
    backend = GridWorldBackend.from_world(world)
    assert reference[180] == pytest.approx(2.9, abs=0.01)
    assert backend.cast(np.array([3.0, 2.0, 0.0]), source="boxes")[180] == pytest.approx(2.9)
    assert backend.cast(np.array([3.0, 2.0, 0.0]), source="grid")[180] == pytest.approx(0.8)


def test_ray_from_inside_an_obstacle_reads_range_min() -> None:
    backend = GridWorldBackend.from_world(room())
    ranges = backend.cast(np.array([[0.05, 2.0, 0.0]]))
    assert np.all(ranges == np.float32(LIDAR.range_min))


def test_ranges_beyond_range_max_are_inf() -> None:
    long_hall = World(
        "hall", None, (12.0, 1.0), (Box(11.95, 0.5, 0.05, 0.5), Box(0.05, 0.5, 0.05, 0.5))
    )
    backend = GridWorldBackend.from_world(long_hall)
    ranges = backend.cast(np.array([3.0, 0.5, 0.0]))
    assert np.isinf(ranges[180])  # the far wall is 8.9 m away
    assert ranges[0] == pytest.approx(2.9, abs=1e-4)


def test_cast_rejects_bad_shapes() -> None:
    backend = GridWorldBackend(rasterize(room()))
    with pytest.raises(ValueError):
        backend.cast(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="boxes"):
        backend.cast(np.zeros((1, 3)), source="boxes")


# ----------------------------------------------------------------------------------- collision
def test_disc_touching_a_wall_collides_and_clear_disc_does_not() -> None:
    backend = GridWorldBackend.from_world(room())
    face = WALL  # the left wall's inner face, on a cell boundary
    r = ROBOT.body_radius
    xy = np.array([[face + r - 0.001, 2.0], [face + r + 0.1, 2.0], [face + r - 0.05, 2.0]])
    assert backend.collides(xy).tolist() == [True, False, True]
    assert backend.collides(xy[1:2], margin=0.11).tolist() == [True]


def _distance_to_box(xy: np.ndarray, box: Box) -> np.ndarray:
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    d = xy - (box.cx, box.cy)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    outside = np.maximum(np.abs(local) - (box.hx, box.hy), 0.0)
    return np.hypot(outside[:, 0], outside[:, 1])


def test_collision_agrees_with_exact_geometry_to_a_cell() -> None:
    world = room()
    backend = GridWorldBackend.from_world(world)
    xy = np.random.default_rng(0).uniform((0.0, 0.0), world.size_m, size=(4000, 2))
    clearance = np.min([_distance_to_box(xy, b) for b in world.boxes], axis=0)
    got = backend.collides(xy)
    # The raster moves a face by at most half a cell (its diagonal at a corner).
    sure = np.abs(clearance - ROBOT.body_radius) > 0.75 * 0.05
    assert np.array_equal(got[sure], clearance[sure] <= ROBOT.body_radius)
    assert got[sure].any() and not got[sure].all()


def test_leaving_the_grid_collides() -> None:
    backend = GridWorldBackend(rasterize(World("empty", None, (4.0, 4.0), ())))
    got = backend.collides(np.array([[2.0, 2.0], [0.1, 2.0], [-1.0, 2.0], [2.0, 3.9]]))
    assert got.tolist() == [False, True, True, True]


def test_collision_matches_pybullet_at_contact_and_clear() -> None:
    world = room()
    backend = GridWorldBackend.from_world(world)
    r = ROBOT.body_radius
    poses = [(WALL + r - 0.002, 2.0, 0.0), (WALL + r + 0.05, 2.0, 0.0), (3.0, 2.0, 0.0)]
    with PybulletSim(world) as sim:
        expected = []
        for pose in poses:
            sim.reset(pose)
            expected.append(sim.in_collision())
    assert expected == [True, False, False]
    assert backend.collides(np.array(poses)).tolist() == expected


# ----------------------------------------------------------------------------------- kinematics
@pytest.fixture(scope="module")
def backend() -> GridWorldBackend:
    return GridWorldBackend.from_world(room())


def test_equal_wheel_speeds_drive_straight(backend: GridWorldBackend) -> None:
    poses = np.array([[1.0, 1.0, 0.3], [2.0, 2.0, -2.0]])
    w, dt = 8.0, 0.1
    out = backend.step_diff_drive(poses, np.full((2, 2), w), dt)
    v = ROBOT.wheel_radius * w
    expected = poses[:, :2] + v * dt * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], 1)
    np.testing.assert_allclose(out[:, :2], expected, atol=1e-12)
    np.testing.assert_allclose(out[:, 2], poses[:, 2], atol=1e-12)


def test_opposite_wheel_speeds_turn_in_place(backend: GridWorldBackend) -> None:
    poses = np.array([[1.0, 1.0, 0.0]])
    w, dt = 5.0, 0.5
    out = backend.step_diff_drive(poses, np.array([[-w, w]]), dt)
    expected_yaw = 2.0 * ROBOT.wheel_radius * w / ROBOT.wheel_separation * dt
    np.testing.assert_allclose(out[0], [1.0, 1.0, expected_yaw], atol=1e-12)


def test_arc_matches_fine_euler_integration(backend: GridWorldBackend) -> None:
    pose = np.array([[1.0, 2.0, 0.4]])
    wheels = np.array([[4.0, 11.0]])
    out = backend.step_diff_drive(pose, wheels, 1.0)
    v = ROBOT.wheel_radius * wheels.mean()
    w = ROBOT.wheel_radius * (wheels[0, 1] - wheels[0, 0]) / ROBOT.wheel_separation
    x, y, yaw = pose[0]
    n = 100_000
    for _ in range(n):
        x, y, yaw = x + v * math.cos(yaw) / n, y + v * math.sin(yaw) / n, yaw + w / n
    np.testing.assert_allclose(out[0], [x, y, math.remainder(yaw, 2 * math.pi)], atol=1e-4)


def test_wheel_speeds_are_clipped_and_yaw_wrapped(backend: GridWorldBackend) -> None:
    out = backend.step_diff_drive(np.array([[1.0, 1.0, 3.0]]), np.array([[-100.0, 100.0]]), 0.1)
    expected = 3.0 + ROBOT.max_angular_speed * 0.1
    assert out[0, 2] == pytest.approx(math.remainder(expected, 2 * math.pi))
    assert -math.pi <= out[0, 2] <= math.pi


def test_step_returns_poses_ranges_and_collisions(backend: GridWorldBackend) -> None:
    poses = np.array([[3.0, 2.0, 0.0], [0.35, 2.0, math.pi]])
    new, ranges, collided = backend.step(poses, np.full((2, 2), ROBOT.max_wheel_speed), 0.2)
    assert new.shape == (2, 3) and ranges.shape == (2, LIDAR.beams)
    assert collided.tolist() == [False, True]  # the second drove 0.1 m into the left wall


def test_thread_count_does_not_change_results(closed) -> None:
    world, poses, _ = closed
    serial = GridWorldBackend.from_world(world, threads=1).cast(poses)
    np.testing.assert_array_equal(serial, GridWorldBackend.from_world(world).cast(poses))
    with pytest.raises(ValueError, match="threads"):
        GridWorldBackend.from_world(world, threads=0)

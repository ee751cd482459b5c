"""Both physics backends satisfy the bridge's ``SimBackend`` protocol, by shape and by behaviour."""

from __future__ import annotations

import ast
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.bridge.kinematic_sim import KinematicSim
from sim_bridge.bridge.pybullet_sim import PybulletSim, SimOdometry
from sim_bridge.bridge.sim_backend import PHYSICS, SimBackend, open_sim
from sim_bridge.worlds.floorplan import Box, World

WALL = 0.1
LIMIT = DEFAULT_SPEC.robot.max_wheel_speed
BRIDGE_MODULES = ("bridge/node.py", "bridge/episodes.py", "bridge/loops.py")


def room() -> World:
    """A bare 4 x 3 m room of 0.1 m walls."""
    w, h = 4.0, 3.0
    return World(
        "room",
        None,
        (w, h),
        (
            Box(w / 2, WALL / 2, w / 2, WALL / 2),
            Box(w / 2, h - WALL / 2, w / 2, WALL / 2),
            Box(WALL / 2, h / 2, WALL / 2, h / 2),
            Box(w - WALL / 2, h / 2, WALL / 2, h / 2),
        ),
    )


@pytest.fixture(params=PHYSICS)
def backend(request: pytest.FixtureRequest) -> Iterator[SimBackend]:
    sim = open_sim(request.param, room(), DEFAULT_SPEC)
    try:
        yield sim
    finally:
        sim.close()


def _protocol_members() -> set[str]:
    return set(SimBackend.__annotations__) | {
        name for name in vars(SimBackend) if not name.startswith("_")
    }


def test_open_sim_builds_each_kind_and_both_satisfy_the_protocol() -> None:
    expected = {"pybullet": PybulletSim, "kinematic": KinematicSim}
    assert set(expected) == set(PHYSICS)
    for physics, cls in expected.items():
        sim = open_sim(physics, room(), DEFAULT_SPEC)
        try:
            assert type(sim) is cls
            assert isinstance(sim, SimBackend)
        finally:
            sim.close()


def test_the_protocol_check_can_fail() -> None:
    """The isinstance check is not vacuous: an object lacking one member is refused."""

    class NoCamera:
        time_step = 0.1
        time = 0.0
        wheel_command = (0.0, 0.0)

        def reset(self, pose: tuple[float, float, float]) -> None: ...
        def set_wheel_speeds(self, left: float, right: float) -> None: ...
        def step(self, dt: float) -> None: ...
        def pose(self) -> tuple[float, float, float]: ...
        def odometry(self) -> SimOdometry: ...
        def in_collision(self) -> bool: ...
        def scan(self) -> np.ndarray: ...
        def close(self) -> None: ...

    assert not isinstance(NoCamera(), SimBackend)
    NoCamera.camera = lambda self: np.zeros((1, 1, 3), np.uint8)  # type: ignore[attr-defined]
    assert isinstance(NoCamera(), SimBackend)


def test_open_sim_refuses_an_unknown_kind() -> None:
    with pytest.raises(ValueError, match="physics must be one of pybullet, kinematic"):
        open_sim("mujoco", room(), DEFAULT_SPEC)


def test_the_protocol_covers_every_sim_member_the_bridge_uses() -> None:
    """``self.sim.X`` / ``old.X`` / ``sim.X`` in the bridge modules: each X is in the protocol."""
    used: set[str] = set()
    root = Path(__file__).resolve().parents[1] / "sim_bridge"
    for name in BRIDGE_MODULES:
        for node in ast.walk(ast.parse((root / name).read_text())):
            if not isinstance(node, ast.Attribute):
                continue
            owner = node.value
            if isinstance(owner, ast.Attribute) and owner.attr == "sim":  # self.sim.X
                used.add(node.attr)
            elif isinstance(owner, ast.Name) and owner.id in ("sim", "old"):  # Episodes._install
                used.add(node.attr)
    assert {"step", "scan", "camera", "pose"} <= used  # the walk found the calls at all
    assert used <= _protocol_members(), used - _protocol_members()


def test_backend_drives_senses_and_keeps_time(backend: SimBackend) -> None:
    assert isinstance(backend, SimBackend)
    backend.reset((1.0, 1.5, 0.0))
    assert backend.pose() == pytest.approx((1.0, 1.5, 0.0), abs=1e-3)
    assert backend.wheel_command == (0.0, 0.0)
    assert not backend.in_collision()

    backend.set_wheel_speeds(2 * LIMIT, 2 * LIMIT)
    assert backend.wheel_command == pytest.approx((LIMIT, LIMIT))  # clipped to the spec
    backend.set_wheel_speeds(5.0, 5.0)
    t0 = backend.time
    for _ in range(5):
        backend.step(0.1)
    assert backend.time == pytest.approx(t0 + 0.5)
    x, y, yaw = backend.pose()
    assert 1.05 < x < 1.0 + 0.5 * 5.0 * DEFAULT_SPEC.robot.wheel_radius + 0.05
    assert y == pytest.approx(1.5, abs=0.02) and yaw == pytest.approx(0.0, abs=0.05)

    odom = backend.odometry()
    assert isinstance(odom, SimOdometry)
    assert (odom.x, odom.y) == pytest.approx((x, y), abs=1e-6)
    assert odom.vx > 0 and odom.stamp == pytest.approx(backend.time)

    lidar = DEFAULT_SPEC.lidar
    ranges = backend.scan()
    assert ranges.shape == (lidar.beams,) and ranges.dtype == np.float32
    ahead = int(np.argmin(np.abs(lidar.angle_min + np.arange(lidar.beams) * lidar.angle_increment)))
    assert ranges[ahead] == pytest.approx(4.0 - WALL - x, abs=0.1)  # the east wall, dead ahead

    cam = DEFAULT_SPEC.camera
    image = backend.camera()
    assert image.shape == (cam.height, cam.width, 3) and image.dtype == np.uint8

    before = backend.time
    backend.reset((2.0, 1.5, math.pi / 2))
    assert backend.time == before  # time never goes back, not even on reset
    assert backend.pose() == pytest.approx((2.0, 1.5, math.pi / 2), abs=1e-3)


def test_backend_reports_a_collision_against_a_wall(backend: SimBackend) -> None:
    backend.reset((0.8, 1.5, math.pi))  # facing the west wall, 0.7 m from its face
    assert not backend.in_collision()
    backend.set_wheel_speeds(LIMIT, LIMIT)
    hits = []
    for _ in range(60):
        backend.step(0.1)
        hits.append(backend.in_collision())
    assert any(hits), "drove into the wall without a collision"
    assert backend.pose()[0] < 0.8  # it did drive west
    backend.close()
    backend.close()  # closing twice is safe for both

"""The robot/sensor/subgoal contract every part of pew-nav agrees on.

One frozen :class:`Spec` is written into every exported ONNX model as JSON and checked by the
runtime at load time, so a model trained for one robot cannot silently drive another. Defaults
come from the paper and, where the paper is silent, from its iGibson TurtleBot setting
(see docs/design.md section 4).

Conventions used everywhere:

* Robot frame: x forward, y left, yaw counter-clockwise, angles in radians.
* Lidar beam ``i`` points at ``angle_min + i * angle_increment`` in the robot frame
  (``angle_min = -fov / 2``), like ``sensor_msgs/LaserScan``.
* Subgoal action indices: ``0..8`` are the grid points in ``grid_points()`` order
  (x outer, y inner), ``9..22`` the in-place rotations in ``rotation_angles()`` order.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

SPEC_VERSION = 1


class SpecError(ValueError):
    """A spec value is out of range, inconsistent, or does not match another spec."""


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise SpecError(message)


@dataclass(frozen=True)
class RobotSpec:
    """Differential-drive base (TurtleBot2-like, as iGibson's Turtlebot)."""

    body_radius: float = 0.18
    wheel_radius: float = 0.035
    wheel_separation: float = 0.23
    max_wheel_speed: float = 14.3  # rad/s, ~0.5 m/s at the rim

    def __post_init__(self) -> None:
        _check(self.body_radius > 0, f"robot.body_radius must be > 0, got {self.body_radius}")
        _check(self.wheel_radius > 0, f"robot.wheel_radius must be > 0, got {self.wheel_radius}")
        _check(
            self.wheel_separation > 0,
            f"robot.wheel_separation must be > 0, got {self.wheel_separation}",
        )
        _check(
            self.max_wheel_speed > 0,
            f"robot.max_wheel_speed must be > 0, got {self.max_wheel_speed}",
        )

    @property
    def max_linear_speed(self) -> float:
        """m/s with both wheels at full speed."""
        return self.wheel_radius * self.max_wheel_speed

    @property
    def max_angular_speed(self) -> float:
        """rad/s when turning in place with the wheels at full opposite speed."""
        return 2.0 * self.wheel_radius * self.max_wheel_speed / self.wheel_separation


@dataclass(frozen=True)
class LidarSpec:
    """Planar lidar; ``policy_beams`` is what the policies see after min-pooling."""

    fov_deg: float = 360.0
    beams: int = 360
    range_min: float = 0.05
    range_max: float = 5.6
    mount_height: float = 0.25
    policy_beams: int = 40
    rate_hz: float = 10.0

    def __post_init__(self) -> None:
        _check(0 < self.fov_deg <= 360, f"lidar.fov_deg must be in (0, 360], got {self.fov_deg}")
        _check(self.beams > 0, f"lidar.beams must be > 0, got {self.beams}")
        _check(self.range_min >= 0, f"lidar.range_min must be >= 0, got {self.range_min}")
        _check(
            self.range_max > self.range_min,
            f"lidar.range_max ({self.range_max}) must exceed lidar.range_min ({self.range_min})",
        )
        _check(self.mount_height > 0, f"lidar.mount_height must be > 0, got {self.mount_height}")
        _check(self.policy_beams > 0, f"lidar.policy_beams must be > 0, got {self.policy_beams}")
        _check(
            self.beams % self.policy_beams == 0,
            f"lidar.policy_beams ({self.policy_beams}) must divide "
            f"lidar.beams ({self.beams}) evenly",
        )
        _check(self.rate_hz > 0, f"lidar.rate_hz must be > 0, got {self.rate_hz}")

    @property
    def angle_min(self) -> float:
        return -math.radians(self.fov_deg) / 2.0

    @property
    def angle_increment(self) -> float:
        return math.radians(self.fov_deg) / self.beams


@dataclass(frozen=True)
class CameraSpec:
    """Forward RGB camera (rgb8)."""

    width: int = 128
    height: int = 128
    hfov_deg: float = 90.0
    mount_height: float = 0.40
    rate_hz: float = 5.0

    def __post_init__(self) -> None:
        _check(self.width > 0 and self.height > 0, "camera.width and camera.height must be > 0")
        _check(0 < self.hfov_deg < 180, f"camera.hfov_deg must be in (0, 180), got {self.hfov_deg}")
        _check(self.mount_height > 0, f"camera.mount_height must be > 0, got {self.mount_height}")
        _check(self.rate_hz > 0, f"camera.rate_hz must be > 0, got {self.rate_hz}")


@dataclass(frozen=True)
class OccupancySpec:
    """Robot-centred square occupancy view built from one scan (paper eq. 4)."""

    cells: int = 128
    resolution: float = 0.05  # m per cell

    def __post_init__(self) -> None:
        _check(self.cells > 0, f"occupancy.cells must be > 0, got {self.cells}")
        _check(self.cells % 2 == 0, f"occupancy.cells must be even, got {self.cells}")
        _check(self.resolution > 0, f"occupancy.resolution must be > 0, got {self.resolution}")

    @property
    def extent_m(self) -> float:
        return self.cells * self.resolution


@dataclass(frozen=True)
class SubgoalSpec:
    """The HL action space: a 3x3 grid in front of the robot plus in-place rotations."""

    grid_x: tuple[float, ...] = (0.5, 1.0, 1.5)
    grid_y: tuple[float, ...] = (0.5, 0.0, -0.5)
    rotation_steps: int = 7  # rotations are +-k*pi/rotation_steps, k = 1..rotation_steps

    def __post_init__(self) -> None:
        # Coerce lists (from JSON) to tuples so equality and hashing behave.
        object.__setattr__(self, "grid_x", tuple(float(v) for v in self.grid_x))
        object.__setattr__(self, "grid_y", tuple(float(v) for v in self.grid_y))
        _check(len(self.grid_x) > 0 and len(self.grid_y) > 0, "subgoals grid must not be empty")
        _check(all(x > 0 for x in self.grid_x), "subgoals.grid_x must all lie in front (> 0)")
        _check(self.rotation_steps >= 0, "subgoals.rotation_steps must be >= 0")

    @property
    def n_grid(self) -> int:
        return len(self.grid_x) * len(self.grid_y)

    @property
    def n_rotations(self) -> int:
        return 2 * self.rotation_steps

    @property
    def n_actions(self) -> int:
        return self.n_grid + self.n_rotations

    def grid_points(self) -> list[tuple[float, float]]:
        """Grid subgoals in the robot frame, x outer and y inner (action indices 0..n_grid-1)."""
        return [(x, y) for x in self.grid_x for y in self.grid_y]

    def rotation_angles(self) -> list[float]:
        """Rotation targets relative to the current heading: +pi/7, -pi/7, +2pi/7, ..."""
        out: list[float] = []
        for k in range(1, self.rotation_steps + 1):
            angle = k * math.pi / self.rotation_steps
            out += [angle, -angle]
        return out


@dataclass(frozen=True)
class ControlSpec:
    """Loop rates, arrival radii and the subgoal timeout."""

    ll_rate_hz: float = 10.0
    hl_rate_hz: float = 5.0
    pew_rate_hz: float = 5.0
    goal_radius: float = 0.30
    subgoal_radius: float = 0.25
    subgoal_timeout_s: float = 8.0
    rotation_tolerance_rad: float = 0.05

    def __post_init__(self) -> None:
        for name in ("ll_rate_hz", "hl_rate_hz", "pew_rate_hz"):
            _check(
                getattr(self, name) > 0, f"control.{name} must be > 0, got {getattr(self, name)}"
            )
        for name in (
            "goal_radius",
            "subgoal_radius",
            "subgoal_timeout_s",
            "rotation_tolerance_rad",
        ):
            _check(
                getattr(self, name) > 0, f"control.{name} must be > 0, got {getattr(self, name)}"
            )

    @property
    def ll_period_s(self) -> float:
        return 1.0 / self.ll_rate_hz


_SECTIONS: dict[str, type] = {
    "robot": RobotSpec,
    "lidar": LidarSpec,
    "camera": CameraSpec,
    "occupancy": OccupancySpec,
    "subgoals": SubgoalSpec,
    "control": ControlSpec,
}


@dataclass(frozen=True)
class Spec:
    """The whole contract. Build with defaults, override sections with ``dataclasses.replace``."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    lidar: LidarSpec = field(default_factory=LidarSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    occupancy: OccupancySpec = field(default_factory=OccupancySpec)
    subgoals: SubgoalSpec = field(default_factory=SubgoalSpec)
    control: ControlSpec = field(default_factory=ControlSpec)
    version: int = SPEC_VERSION

    def __post_init__(self) -> None:
        _check(
            self.version == SPEC_VERSION,
            f"spec.version {self.version} is not supported (this build knows {SPEC_VERSION})",
        )
        # The LL must be able to stop before the nearest lidar return it can see.
        _check(
            self.lidar.range_min < self.robot.body_radius,
            "lidar.range_min must be below robot.body_radius, or contacts are invisible",
        )

    # Derived sizes that the observation vectors and networks depend on.
    @property
    def ll_obs_dim(self) -> int:
        return self.lidar.policy_beams + 2 + 2

    @property
    def hl_obs_dim(self) -> int:
        return self.lidar.policy_beams + 2 + self.pew_dim

    @property
    def pew_dim(self) -> int:
        return self.subgoals.n_grid * 5

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """Canonical JSON (sorted keys) so two equal specs give identical strings."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Spec:
        if not isinstance(data, dict):
            raise SpecError(f"spec must be a JSON object, got {type(data).__name__}")
        unknown = set(data) - set(_SECTIONS) - {"version"}
        if unknown:
            raise SpecError(f"unknown spec section(s): {', '.join(sorted(unknown))}")
        kwargs: dict[str, Any] = {}
        for name, section_cls in _SECTIONS.items():
            if name not in data:
                continue
            values = data[name]
            if not isinstance(values, dict):
                raise SpecError(f"spec.{name} must be an object, got {type(values).__name__}")
            known = {f.name for f in dataclasses.fields(section_cls)}
            bad = set(values) - known
            if bad:
                raise SpecError(f"unknown field(s) in spec.{name}: {', '.join(sorted(bad))}")
            try:
                kwargs[name] = section_cls(**values)
            except TypeError as exc:  # e.g. a list where a number belongs
                raise SpecError(f"spec.{name}: {exc}") from exc
        if "version" in data:
            kwargs["version"] = data["version"]
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> Spec:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SpecError(f"spec is not valid JSON: {exc}") from exc
        return cls.from_dict(data)

    def differences(self, other: Spec) -> list[str]:
        """Human-readable ``section.field: mine != theirs`` lines; empty when equal."""
        mine, theirs = _flatten(self.to_dict()), _flatten(other.to_dict())
        out = []
        for key in sorted(set(mine) | set(theirs)):
            if mine.get(key) != theirs.get(key):
                out.append(f"{key}: {mine.get(key)!r} != {theirs.get(key)!r}")
        return out


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = list(value) if isinstance(value, tuple) else value
    return out


DEFAULT_SPEC = Spec()

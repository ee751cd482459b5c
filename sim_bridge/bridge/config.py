"""The bridge's settings (:class:`BridgeConfig`), counters (:class:`BridgeStats`) and the
sim-time deadline grid its publications and goal repeats run on (:class:`Schedule`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from pew_runtime.wire.transport import BRIDGE_PORT
from sim_bridge.bridge.protocol import DEFAULT_TIME_LIMIT_S, BridgeMode
from sim_bridge.bridge.sim_backend import PHYSICS
from sim_bridge.worlds.floorplan import World

EPS = 1e-6  # s; sim times are sums of 1/120 s steps and carry float fuzz


@dataclass(frozen=True)
class BridgeConfig:
    """Everything ``pew-nav sim`` can set. ``world`` may also be a :class:`World` (tests)."""

    world: str | int | World = "test-a"
    ns: str = "robot0"
    port: int = BRIDGE_PORT
    zenoh_config_file: str | None = None
    zenoh_credentials_file: str | None = None  # one line user:password (usrpwd login)
    lockstep: bool = False
    gui: bool = False
    start: tuple[float, float, float] | None = None  # with goal: an episode from launch
    goal: tuple[float, float] | None = None
    time_limit_s: float = DEFAULT_TIME_LIMIT_S
    cmd_timeout_s: float = 0.5  # real-time mode: wall seconds without a command -> zero
    lockstep_timeout_s: float = 1.0  # lockstep: wall seconds to wait for the answer
    odom_rate_hz: float = 50.0
    odom_noise: float = 0.0
    seed: int = 0  # odometry noise
    diagnostics_period_s: float = 1.0  # wall
    goal_repeat_s: float = 1.0  # sim; re-send goal_pose for late joiners
    # "pybullet": dynamics, rayTestBatch lidar, contact points (the robot stand-in).
    # "kinematic": the training env's arc kinematics, grid lidar and disc-vs-cells collision
    # (sim_bridge.bridge.kinematic_sim), camera still rendered by pybullet: for evaluation that must
    # reproduce the in-process numbers.
    physics: str = "pybullet"
    # Lockstep only: publish the camera every control period instead of at the camera rate,
    # so a runtime deciding the moment a subgoal ends sees the image of that very step.
    camera_every_step: bool = False
    # Directories whose ROS map files a sim/reset may name (--maps); none: no map files over
    # the network, only test worlds and seeds (sim_bridge.worlds.access).
    maps: tuple[str, ...] = ()
    spec: Spec = DEFAULT_SPEC

    def __post_init__(self) -> None:
        if self.physics not in PHYSICS:
            raise ValueError(f"physics must be one of {', '.join(PHYSICS)}, got {self.physics!r}")
        for name in ("time_limit_s", "cmd_timeout_s", "lockstep_timeout_s", "odom_rate_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.start is not None and self.goal is None:
            raise ValueError("start needs a goal")
        object.__setattr__(self, "maps", tuple(str(d) for d in self.maps))
        for directory in self.maps:
            if not Path(directory).is_dir():
                raise ValueError(f"--maps {directory}: not a directory")

    @property
    def mode(self) -> BridgeMode:
        return BridgeMode.LOCKSTEP if self.lockstep else BridgeMode.REALTIME


@dataclass
class BridgeStats:
    """Counters since the bridge started (diagnostics report them; tests read them)."""

    commands_received: int = 0
    bad_commands: int = 0  # undecodable or non-finite
    stale_commands: int = 0  # lockstep: stamp did not match the awaited scan
    command_timeouts: int = 0
    collisions: int = 0
    slips: int = 0  # real-time mode: re-anchored after falling behind
    steps: int = 0  # physics steps
    periods: int = 0  # lockstep control periods
    scans_sent: int = 0
    images_sent: int = 0
    odoms_sent: int = 0
    max_late_s: float = 0.0  # real-time mode: worst tick lateness in the current window


@dataclass
class Schedule:
    """Deadlines on a sim-time grid ``origin + k * period``; a missed deadline is skipped, not
    queued. ``restart`` moves the grid's origin (an episode's first instant), so what is due in
    an episode never depends on how long the bridge ran before it."""

    period: float
    next_due: float = 0.0
    origin: float = 0.0

    def restart(self, now: float) -> None:
        """Put the grid's origin at ``now``: due now, then every period after."""
        self.origin = self.next_due = now

    def due(self, now: float) -> bool:
        if now + EPS < self.next_due:
            return False
        k = math.floor((now + EPS - self.origin) / self.period) + 1
        self.next_due = self.origin + k * self.period
        return True

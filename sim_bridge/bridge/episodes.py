"""Episodes on the bridge: what a reset asks for, how one ends, and the world it runs in.

:func:`plan_task` turns a ``sim/reset`` request into a start and a goal; :class:`Episode` books
every physics step (path length, collisions) and ends the episode on arrival, contact or time;
:class:`Episodes` owns the world, its physics and the episode on it, on the sim thread: it steps
and drives the physics, starts an episode (loading its world first when it names another),
keeps the bridge's clock and reports ``sim/status``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pew_runtime.wire.stamps import wire_stamp
from pew_runtime.wire.types import WheelCommand
from sim_bridge.bridge.config import EPS, BridgeConfig, BridgeStats
from sim_bridge.bridge.protocol import (
    DEFAULT_BAND,
    DEFAULT_TIME_LIMIT_S,
    EpisodeState,
    EpisodeStatus,
    ResetReply,
    ResetRequest,
)
from sim_bridge.bridge.sim_backend import SimBackend, open_sim
from sim_bridge.worlds.access import network_world
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.reachability import WorldMap, sample_start_goal


@dataclass
class Episode:
    """One episode's task and its bookkeeping so far (id 0: none started yet)."""

    id: int = 0
    state: EpisodeState = EpisodeState.IDLE
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal: tuple[float, float] | None = None
    start_time: float = 0.0
    # What the episode's goal_pose carries: the instant it went out (in lockstep one period
    # before start_time, see Episodes.begin), the same in every repeat.
    goal_stamp: float = 0.0
    end_time: float | None = None
    time_limit_s: float = DEFAULT_TIME_LIMIT_S
    path_length_m: float = 0.0
    collisions: int = 0

    def advance(
        self,
        moved_m: float,
        distance_to_goal_m: float,
        colliding: bool,
        contact_began: bool,
        now: float,
        goal_radius: float,
    ) -> tuple[bool, bool]:
        """Book one physics step; (a collision was counted, the episode ended now)."""
        if self.state is EpisodeState.IDLE:
            # Nothing ends before the first episode, but a contact is still a collision.
            self.collisions += int(contact_began)
            return contact_began, False
        if self.state.terminal:
            return False, False  # resting where it ended; nothing more to count
        self.path_length_m += moved_m
        if colliding:  # any contact ends the episode, even one it started in
            self.collisions += 1
            return True, self._end(EpisodeState.COLLISION, now)
        if distance_to_goal_m <= goal_radius:
            return False, self._end(EpisodeState.ARRIVED, now)
        if now - self.start_time >= self.time_limit_s - EPS:
            return False, self._end(EpisodeState.TIMEOUT, now)
        return False, False

    def _end(self, state: EpisodeState, now: float) -> bool:
        self.state, self.end_time = state, now
        return True


def home_pose(world_map: WorldMap) -> tuple[float, float, float]:
    """The free cell farthest from any obstacle, facing +x: a safe place to stand when idle."""
    clearance = np.where(world_map.free, world_map.clearance, -1.0)
    row, col = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    if clearance[row, col] < 0:
        raise ValueError(f"world {world_map.name!r} has no free space for the robot")
    x, y = world_map.cell_center((int(row), int(col)))
    return float(x), float(y), 0.0


def _world_key(world: str | int) -> str:
    """The name ``load_world`` would give, without loading when it can be told from the text."""
    text = str(world).strip()
    return f"seed-{text}" if text.isdigit() else text


@dataclass(frozen=True)
class EpisodePlan:
    """Where an episode starts and where it must get to."""

    start: tuple[float, float, float]
    goal: tuple[float, float]
    euclidean_m: float
    geodesic_m: float | None  # None: unreachable


def plan_task(
    request: ResetRequest,
    world_map: WorldMap,
    here: tuple[float, float, float],
    episode_id: int,
) -> EpisodePlan:
    """The task a reset asks for, or ValueError saying why it cannot be had.

    ``here`` is where a goal-only request starts (the robot's pose, or the home pose of a world
    being loaded); ``episode_id`` seeds the sampler when the request gives no seed.
    """
    if request.goal is None:
        band = request.band or DEFAULT_BAND
        seed = episode_id if request.seed is None else request.seed
        sampled = sample_start_goal(world_map, np.random.default_rng(seed), band)[0]
        start = (*sampled.start, sampled.yaw)
        return EpisodePlan(start, sampled.goal, sampled.euclidean, sampled.geodesic)
    start = here if request.start is None else request.start
    goal = request.goal
    if not world_map.is_free(start[:2]):
        raise ValueError(
            f"start ({start[0]:g}, {start[1]:g}) is not in the robot's free space of "
            f"world {world_map.name!r}"
        )
    if world_map.cell(goal) is None:
        raise ValueError(f"goal ({goal[0]:g}, {goal[1]:g}) is outside world {world_map.name!r}")
    geodesic = world_map.geodesic(start[:2], goal)
    euclidean = math.hypot(goal[0] - start[0], goal[1] - start[1])
    return EpisodePlan(start, goal, euclidean, geodesic if math.isfinite(geodesic) else None)


class Episodes:
    """The world the bridge runs in, its physics and the episode on it (sim thread only).

    ``started`` is called once a reset has placed the robot and begun the episode, ``ended`` the
    moment an episode ends, after the wheels are zeroed: the node publishes the news, and the loop
    forgets the last command. The world is ``config.world`` until a reset names another.
    """

    def __init__(
        self,
        config: BridgeConfig,
        stats: BridgeStats,
        *,
        started: Callable[[], None],
        ended: Callable[[], None],
    ) -> None:
        self._config = config
        self._spec = config.spec
        self._stats = stats
        self._started = started
        self._ended = ended
        self._sim: SimBackend | None = None  # None once closed
        self._clock_offset = 0.0  # sim time carried over world reloads, so /clock never rewinds
        world = config.world if isinstance(config.world, World) else load_world(config.world)
        self._install(world, WorldMap(world, self._spec.robot.body_radius))
        self._episode = Episode(time_limit_s=config.time_limit_s)
        self._was_colliding = False
        # Physics steps in one control period (a lockstep period; the settling after a reset).
        self.steps_per_period = max(1, round(self._spec.control.ll_period_s / self.sim.time_step))
        self.period_s = self.steps_per_period * self.sim.time_step

    # ------------------------------------------------------------------------------ state
    @property
    def sim(self) -> SimBackend:
        """The physics of the current world (a world reload replaces it)."""
        if self._sim is None:
            raise RuntimeError("the bridge's physics is closed")
        return self._sim

    @property
    def closed(self) -> bool:
        return self._sim is None

    @property
    def world(self) -> World:
        return self._world

    @property
    def world_map(self) -> WorldMap:
        return self._world_map

    @property
    def episode(self) -> Episode:
        """The current episode (replaced by each reset; read it, do not keep it)."""
        return self._episode

    @property
    def now(self) -> float:
        """Bridge sim time: monotonic over resets and world reloads."""
        return self._clock_offset + self.sim.time

    def stamp(self) -> float:
        """``now`` as receivers will decode it (so echoed stamps compare equal)."""
        return wire_stamp(self.now)

    # ------------------------------------------------------------------------------ physics
    def drive(self, command: WheelCommand | None) -> None:
        """Command the wheels; no command, or an ended episode, holds the robot still."""
        if command is None or self._episode.state.terminal:
            self.sim.set_wheel_speeds(0.0, 0.0)
        else:
            self.sim.set_wheel_speeds(command.left, command.right)

    def hold(self) -> None:
        """Zero the wheels."""
        self.sim.set_wheel_speeds(0.0, 0.0)

    def step(self) -> None:
        """One physics step, booked on the episode (which may end on it)."""
        sim = self.sim
        before = sim.pose()
        sim.step(sim.time_step)
        self._stats.steps += 1
        self._track(before)

    def _track(self, before: tuple[float, float, float]) -> None:
        sim = self.sim
        colliding = sim.in_collision()
        contact_began = colliding and not self._was_colliding
        self._was_colliding = colliding
        x, y, _ = sim.pose()
        goal = self._episode.goal
        counted, ended = self._episode.advance(
            moved_m=math.hypot(x - before[0], y - before[1]),
            distance_to_goal_m=math.inf if goal is None else math.hypot(x - goal[0], y - goal[1]),
            colliding=colliding,
            contact_began=contact_began,
            now=self.now,
            goal_radius=self._spec.control.goal_radius,
        )
        self._stats.collisions += int(counted)
        if ended:
            self.hold()
            self._ended()

    def close(self) -> None:
        """Release the physics (safe to call twice)."""
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    # ------------------------------------------------------------------------------ episodes
    def status(self) -> EpisodeStatus:
        """The episode as ``sim/status`` reports it."""
        ep = self._episode
        pose = self.sim.pose()
        distance = (
            None if ep.goal is None else math.hypot(pose[0] - ep.goal[0], pose[1] - ep.goal[1])
        )
        end = self.now if ep.end_time is None else ep.end_time
        return EpisodeStatus(
            episode=ep.id,
            state=ep.state,
            world=self._world.name,
            mode=self._config.mode,
            sim_time_s=self.now,
            time_s=0.0 if ep.id == 0 else end - ep.start_time,
            time_limit_s=ep.time_limit_s,
            path_length_m=ep.path_length_m,
            pose=pose,
            goal=ep.goal,
            distance_to_goal_m=distance,
            collisions=ep.collisions,
        )

    def start(self, request: ResetRequest) -> ResetReply:
        """Validate everything first, then commit: a refused reset leaves the bridge as it was."""
        world, world_map = self._world, self._world_map
        if request.world is not None and _world_key(request.world) != self._world.name:
            world = network_world(request.world, self._config.maps)  # never any file elsewhere
            world_map = WorldMap(world, self._spec.robot.body_radius)
        same_world = world is self._world
        here = self.sim.pose() if same_world else home_pose(world_map)
        episode_id = self._episode.id + 1
        task = plan_task(request, world_map, here, episode_id)
        if not same_world:
            self._install(world, world_map)
        self.sim.reset(task.start)
        self._settle()
        limit = self._config.time_limit_s if request.time_limit_s is None else request.time_limit_s
        self._episode = Episode(
            id=episode_id,
            state=EpisodeState.RUNNING,
            start=task.start,
            goal=task.goal,
            start_time=self.now,
            goal_stamp=self.now,
            time_limit_s=limit,
        )
        self._started()
        return ResetReply(
            episode=episode_id,
            world=world.name,
            start=task.start,
            goal=task.goal,
            euclidean_m=task.euclidean_m,
            geodesic_m=task.geodesic_m,
            time_limit_s=limit,
            stamp=wire_stamp(self.now + (self.period_s if self._config.lockstep else 0.0)),
        )

    def begin(self) -> None:
        """Lockstep: the runtime has answered the episode's first scan, which went out right
        after its goal. Zenoh keeps no order across keys, so the runtime may have seen that scan
        before or after the goal; it takes a goal only from the step after the goal's stamp, and
        this period at rest is that step's prelude: the episode's clock starts after it, when the
        goal has had a whole exchange to arrive. Every run of an episode then starts alike."""
        self._settle()
        self._episode.start_time = self.now

    def _settle(self) -> None:
        """One control period at rest after placing the robot: it lands on its wheels, and the
        next stamp is certainly newer than any scan an old answer could refer to."""
        sim = self.sim
        sim.set_wheel_speeds(0.0, 0.0)
        for _ in range(self.steps_per_period):
            sim.step(sim.time_step)
            self._stats.steps += 1
        self._was_colliding = sim.in_collision()

    def _install(self, world: World, world_map: WorldMap) -> None:
        """Build the physics for ``world`` (replacing the current one) and place the robot."""
        cfg = self._config
        pose = home_pose(world_map)
        old = self._sim
        if old is not None and cfg.gui:
            old.close()  # pybullet allows one GUI per process: the old one must go first
        sim = open_sim(
            cfg.physics, world, self._spec, gui=cfg.gui, seed=cfg.seed, odom_noise=cfg.odom_noise
        )
        if old is not None:
            # Carry the clock over, one period on, so stamps keep increasing.
            self._clock_offset += old.time + self._spec.control.ll_period_s
            old.close()
        self._sim, self._world, self._world_map = sim, world, world_map
        sim.reset(pose)

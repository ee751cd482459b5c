"""Which world each slot of a vectorised training env runs its next episode in.

Three ways, which a preset names with a :class:`Worlds`:

* fixed worlds, slots spread over them (``k mod n``);
* fixed worlds in sequence: every slot in world 0 for ``sequence_episodes`` episodes (counted
  over all slots), then world 1, ...; the paper trains its policies in its ten environments in
  turn;
* streamed: slot k has a world of its own and moves to the stream's next fresh home every
  ``episodes_per_world`` episodes (``training.worlds.stream``).

The envs keep indexing ``worlds[world_of[k]]``; this class owns how those change. Listeners
(``on_swap``) are told when a world index gets a new world, so caches built per world (the
renderer's pybullet scenes, the oracle's labeller, pose samplers) follow.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pew_runtime.contract.spec import Spec
from sim_bridge.worlds.reachability import WorldMap
from training.worlds.nav_worlds import NavWorld, load_nav_worlds, policy_world_seeds
from training.worlds.stream import StreamConfig, WorldStream


@dataclass(frozen=True)
class Worlds:
    """Where a trainer's worlds come from: ``fixed`` policy worlds (side by side, or in turn
    with ``sequence_episodes`` > 0), or a ``stream`` of fresh homes from the train split."""

    fixed: int = 10
    sequence_episodes: int = 0
    stream: StreamConfig | None = None

    def describe(self) -> str:
        if self.stream is not None:
            s = self.stream
            scans = f", a share {s.scan_share:g} of them as SLAM maps" if s.scan_share else ""
            return (
                f"a stream of fresh homes ({s.area_m2[0]:g}-{s.area_m2[1]:g} m^2, "
                f"{s.rooms[0]}-{s.rooms[1]} rooms, furniture x{s.furniture_keep[0]:g}-"
                f"{s.furniture_keep[1]:g}, a new one per slot every {s.episodes_per_world} "
                f"episodes{scans})"
            )
        turn = f" in turn, {self.sequence_episodes} episodes each" if self.sequence_episodes else ""
        return f"{self.fixed} fixed world{'s' if self.fixed != 1 else ''}{turn}"

    def build(
        self, n_slots: int, spec: Spec, seed: int = 0
    ) -> tuple[list[NavWorld], WorldStream | None]:
        """(starting worlds, stream or None) for an env of ``n_slots`` slots; close the stream
        (or let the env's owner do it) when training ends."""
        if self.stream is None:
            return load_nav_worlds(policy_world_seeds(self.fixed), spec), None
        stream = WorldStream(self.stream, seed)
        return stream_start_worlds(stream, n_slots, spec), stream

    def slots(self, n_slots: int, spec: Spec, seed: int = 0, with_maps: bool = True) -> WorldSlots:
        """The world slots of an env of ``n_slots`` slots (``training.envs.base``'s ``slots``):
        the starting worlds, the stream if any, the sequence; closing the env closes the
        stream. ``with_maps``: build each world's WorldMap (start-goal envs need them)."""
        worlds, stream = self.build(n_slots, spec, seed)
        return WorldSlots(worlds, n_slots, spec, stream, self.sequence_episodes, with_maps)


class WorldSlots:
    def __init__(
        self,
        worlds: list[NavWorld],
        n_slots: int,
        spec: Spec,
        stream: WorldStream | None = None,
        sequence_episodes: int = 0,
        with_maps: bool = True,
    ) -> None:
        if not worlds:
            raise ValueError("a training env needs at least one world")
        if stream is not None and len(worlds) != n_slots:
            raise ValueError(
                f"a streamed env needs one starting world per slot ({n_slots}), got {len(worlds)}"
            )
        if stream is not None and sequence_episodes:
            raise ValueError("streamed worlds and worlds in sequence exclude each other")
        self.spec, self.stream, self.sequence_episodes = spec, stream, sequence_episodes
        self.worlds = list(worlds)
        self.with_maps = with_maps
        self.maps = (
            [WorldMap(w.world, spec.robot.body_radius) for w in self.worlds] if with_maps else []
        )
        self.world_of = (
            np.zeros(n_slots, dtype=np.int64)
            if sequence_episodes
            else np.arange(n_slots) % len(self.worlds)
        )
        self.episodes_in_world = np.zeros(n_slots, dtype=np.int64)
        self.episodes = 0  # started, over all slots
        self.seen = {w.world.name for w in self.worlds}
        self.on_swap: list[Callable[[int, NavWorld], None]] = []

    def next_episode(self, k: int) -> int:
        """The world index slot k's next episode runs in (call once per episode start)."""
        self.episodes += 1
        self.episodes_in_world[k] += 1
        if self.sequence_episodes:
            current = min((self.episodes - 1) // self.sequence_episodes, len(self.worlds) - 1)
            self.world_of[k] = current
        elif self.stream is not None:
            if self.episodes_in_world[k] > self.stream.cfg.episodes_per_world:
                self._swap(k)
        return int(self.world_of[k])

    def _swap(self, k: int) -> None:
        """Slot k's world becomes the stream's next home, if one is ready (never waits)."""
        world = self.stream.take() if self.stream is not None else None
        if world is None:
            return
        nav = NavWorld(world, self.spec)
        i = int(self.world_of[k])
        self.worlds[i] = nav
        if self.with_maps:
            self.maps[i] = WorldMap(world, self.spec.robot.body_radius)
        for listener in self.on_swap:
            listener(i, nav)
        self.episodes_in_world[k] = 1
        self.seen.add(world.name)


def stream_start_worlds(stream: WorldStream, n: int, spec: Spec) -> list[NavWorld]:
    """The first ``n`` homes of a stream (waits for them: the env cannot start without)."""
    out = []
    for _ in range(n):
        world = stream.take(block=True)
        if world is None:
            raise RuntimeError("the world stream ran dry")
        out.append(NavWorld(world, spec))
    return out

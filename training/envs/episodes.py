"""The evaluation's episodes, keyed by world identity, and their per-episode records.

An episode depends only on (seed, world identity, distance bin, episode index): a named world
by its name, a procedural one by its seed, a ROS map by the SHA-256 of its YAML and image, an
SDF world by the SHA-256 of its file. So a cell gets the same episodes whatever else
``--worlds`` lists, in whatever order, and ``--episodes 50`` is the first half of
``--episodes 100``. A suite entry (``val``,
``procgen-test``) pools its worlds: episode k runs in world ``k mod m`` as that world's episode
``k // m``, the same episode a run naming that world alone would give.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pew_runtime.contract.navigation import gave_up
from pew_runtime.contract.spec import Spec
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.reachability import WorldMap, sample_start_goal
from sim_bridge.worlds.ros_map import map_from_world
from sim_bridge.worlds.splits import NAMED_WORLDS, entry_worlds

_SEED_NAME = re.compile(r"(?:seed-)?(\d+)")


def world_identity(world: World) -> str:
    """``name:test-a``, ``seed:1234``, ``map:<sha256 of yaml + image>`` or ``sdf:<sha256 of the
    SDF file>``."""
    if world.name in NAMED_WORLDS:
        return f"name:{world.name}"
    if world.meta.get("source") == "ros_map":
        digest = hashlib.sha256()
        for key in ("yaml", "image"):
            digest.update(Path(world.meta[key]).read_bytes())
        return f"map:{digest.hexdigest()}"
    if world.meta.get("source") == "sdf":
        return f"sdf:{world.meta['sha256']}"
    if world.seed is not None:
        return f"seed:{world.seed}"
    raise ValueError(f"world {world.name!r} has no identity (not named, seeded or a map file)")


def _entropy(identity: str) -> list[int]:
    """The identity as eight 32-bit words for ``numpy.random.SeedSequence``."""
    raw = hashlib.sha256(identity.encode()).digest()
    return [int.from_bytes(raw[i : i + 4], "little") for i in range(0, 32, 4)]


def episode_rng(
    seed: int, identity: str, band: tuple[float, float], index: int
) -> np.random.Generator:
    lo_mm, hi_mm = (round(1000 * v) for v in band)
    return np.random.default_rng([seed, *_entropy(identity), lo_mm, hi_mm, index])


@dataclass(frozen=True)
class Episode:
    """One evaluation episode: where it runs and what it asks."""

    world: int  # index into EpisodeSet.worlds
    index: int  # its index within its world and bin (the key with seed, identity, bin)
    start: tuple[float, float, float]
    goal: tuple[float, float]
    geodesic: float


@dataclass
class EpisodeSet:
    """Worlds (each loaded once) and the episodes of every (entry, bin) cell."""

    entries: tuple[str, ...]
    bins: tuple[tuple[float, float], ...]
    worlds: list[World]
    names: list[str]  # what to load each world by (name, seed or map path)
    identities: list[str]
    cells: dict[tuple[int, int], list[Episode]]


def build_episode_set(
    entries: Sequence[str],
    bins: Sequence[tuple[float, float]],
    episodes: int,
    seed: int,
    spec: Spec,
) -> EpisodeSet:
    """The fixed episodes of every entry x bin (see the module docstring for the keying)."""
    names: list[str] = []
    for entry in entries:
        names += [w for w in entry_worlds(entry) if w not in names]
    worlds = [load_world(n) for n in names]
    identities = [world_identity(w) for w in worlds]
    maps: dict[int, WorldMap] = {}
    cells: dict[tuple[int, int], list[Episode]] = {}
    for ei, entry in enumerate(entries):
        members = [names.index(w) for w in entry_worlds(entry)]
        for bi, band in enumerate(bins):
            cell = []
            for k in range(episodes):
                wi, index = members[k % len(members)], k // len(members)
                if wi not in maps:
                    maps[wi] = WorldMap(worlds[wi], spec.robot.body_radius)
                rng = episode_rng(seed, identities[wi], tuple(band), index)
                pair = sample_start_goal(maps[wi], rng, tuple(band), n=1)[0]
                cell.append(Episode(wi, index, (*pair.start, pair.yaw), pair.goal, pair.geodesic))
            cells[(ei, bi)] = cell
    return EpisodeSet(
        tuple(entries), tuple(tuple(b) for b in bins), worlds, names, identities, cells
    )


# ------------------------------------------------------------------------------------------
# Per-episode records


def behaviour_counts(actions: Sequence[int], ends: Sequence[str], spec: Spec) -> dict[str, int]:
    """What the HL did in one episode, from its actions and how each subgoal ended.

    ``turn_reversals``: a rotation immediately followed by a rotation the other way;
    ``abandoned_subgoals``: grid subgoals given up before reaching them (the subgoal timeout T
    ran out, or, through the runtime, the pose jumped away from them).
    """
    n_grid = spec.subgoals.n_grid
    angles = spec.subgoals.rotation_angles()
    sign = [0 if a < n_grid else int(math.copysign(1, angles[a - n_grid])) for a in actions]
    reversals = sum(1 for a, b in itertools.pairwise(sign) if a and b and a != b)
    return {
        "decisions": len(actions),
        "rotation_decisions": sum(1 for s in sign if s),
        "turn_reversals": reversals,
        "abandoned_subgoals": sum(1 for e in ends if gave_up(e)),
    }


LOOP_CELL_M = 0.5  # the grid that tells a place revisited from one passed through once
PROGRESS_M = 0.25  # a subgoal farther from the goal than the last by more than this goes back
STILL_PROGRESSING_S = 10.0  # a timeout whose best distance came this recently was still going
NEAR_GOAL_M = 1.0  # a timeout that ended this close to the goal was nearly there
LOOPING_REVISITS = 5  # a timeout with this many cell revisits went round in circles
TIMEOUT_CAUSES = ("near-goal", "still-progressing", "looping", "stuck")


def looping_measures(
    trajectory: Sequence[Sequence[float]],
    subgoals: Sequence[Sequence[float]],
    goal: Sequence[float],
    time_s: float,
) -> dict[str, float | int]:
    """How much an episode went round in circles, from the positions it passed (one per
    control tick) and the grid subgoals it chose.

    ``cell_revisits``: entries into a ``LOOP_CELL_M`` cell the robot had been in and left
    before; ``backward_subgoals``: subgoals farther from the goal than the one before by more
    than ``PROGRESS_M``; ``best_distance_m``: the closest it came to the goal;
    ``time_since_best_s``: how long before the end that was (from the position's index: one
    position per tick, so a rotation in place counts as time too).
    """
    xy = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
    g = np.asarray(goal[:2], dtype=np.float64)
    if len(xy) == 0:
        return {}
    cells = np.floor(xy / LOOP_CELL_M).astype(np.int64)
    changes = np.flatnonzero(np.any(cells[1:] != cells[:-1], axis=1)) + 1
    entered = [tuple(cells[0])] + [tuple(cells[i]) for i in changes]
    seen: set[tuple[int, ...]] = set()
    revisits = 0
    for cell in entered:
        revisits += cell in seen
        seen.add(cell)
    distance = np.hypot(*(xy - g).T)
    best = int(np.argmin(distance))
    sub = np.asarray(subgoals, dtype=np.float64).reshape(-1, 2)
    sub_distance = np.hypot(*(sub - g).T)
    backward = int(np.sum(np.diff(sub_distance) > PROGRESS_M)) if len(sub) > 1 else 0
    steps = max(len(xy) - 1, 1)
    return {
        "cell_revisits": int(revisits),
        "backward_subgoals": backward,
        "best_distance_m": float(distance[best]),
        "time_since_best_s": float(time_s * (len(xy) - 1 - best) / steps),
    }


def timeout_cause(record: dict[str, Any]) -> str | None:
    """Why a timed-out episode ran out of time (None for other outcomes or without measures):
    ``near-goal`` (ended within ``NEAR_GOAL_M``), ``still-progressing`` (its best distance came
    in the last ``STILL_PROGRESSING_S``), ``looping`` (``LOOPING_REVISITS`` or more cell
    revisits) or ``stuck`` (none of these: it stood or crept without coming back)."""
    if record.get("outcome") != "timeout" or "cell_revisits" not in record:
        return None
    if record.get("end_distance_m", math.inf) <= NEAR_GOAL_M:
        return "near-goal"
    if record["time_since_best_s"] <= STILL_PROGRESSING_S:
        return "still-progressing"
    if record["cell_revisits"] >= LOOPING_REVISITS:
        return "looping"
    return "stuck"


def episode_record(eps: EpisodeSet, episode: Episode, raw: dict[str, Any]) -> dict[str, Any]:
    """The report's record of one episode (coordinates in the map's frame for map worlds);
    ``raw`` is what the env or the runtime run returned."""
    world = eps.worlds[episode.world]
    # In a ROS map world, report in the map's own frame (origin and yaw applied); elsewhere
    # map_from_world is the identity.
    start = [float(v) for v in map_from_world(world, episode.start)]
    goal = [float(v) for v in map_from_world(world, episode.goal)]
    rec: dict[str, Any] = {
        "world": eps.names[episode.world],
        "index": episode.index,
        "start": start,
        "goal": goal,
        "geodesic_m": episode.geodesic,
        "outcome": raw["outcome"],
        "path_length_m": raw["path_length_m"],
        "time_s": raw["time_s"],
    }
    for key in ("decisions", "rotation_decisions", "turn_reversals", "abandoned_subgoals"):
        if key in raw:
            rec[key] = raw[key]
    trajectory = raw.get("trajectory")
    if trajectory:  # where the episode ended: tells a timeout next to the goal from a lost one
        end = np.asarray(trajectory[-1][:2], dtype=np.float64)
        rec["end_distance_m"] = float(np.hypot(*(end - np.asarray(episode.goal[:2]))))
        rec.update(
            looping_measures(trajectory, raw.get("subgoals", ()), episode.goal, raw["time_s"])
        )
        if (cause := timeout_cause(rec)) is not None:
            rec["timeout_cause"] = cause
    return rec

"""A stream of fresh training homes from the ``train`` split, generated off the critical path.

Policies trained on ten fixed worlds learn those ten homes (issue 14: long-range success fell by
0.23 on unseen worlds). A :class:`WorldStream` hands out a new procedural home whenever an env
slot has run ``episodes_per_world`` episodes in its current one, so a run sees hundreds to
thousands of homes of varied size, room count and furniture density.

Generating a home costs 0.1-0.3 s here (``generate_world``), longer than a hundred HL decisions,
so a background process generates ahead into a bounded queue and the learner only takes what is
ready (:meth:`WorldStream.take` never blocks unless asked to). The parent still rasterises the
world and builds its pose sampler and, for camera methods, its pybullet scene: those hold
numba/pybullet state that does not cross processes, and cost 0.01-0.2 s per home.

Which homes: seeds are drawn without repeats from ``STREAM_SEEDS`` (inside ``TRAIN_SEEDS``,
above the PEW data set's and the ``paper`` preset's worlds) in an order fixed by the stream's
seed. Area, rooms and furniture density are drawn from the seed too, so a seed always means the
same home. Furniture is thinned by removing pieces, never moving them: removing an obstacle
cannot disconnect free space, so the generator's connectivity guarantee still holds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import IO

import numpy as np

from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.generate import generate_world
from sim_bridge.worlds.scanned_map import scanned_world
from sim_bridge.worlds.splits import TRAIN_SEEDS

STREAM_SEEDS = range(20_000, TRAIN_SEEDS.stop)
"""Seeds the stream draws from: the train split above the PEW data set (1000+) and the fixed
policy worlds (1100+), so a stream never repeats a home another training stage used."""


@dataclass(frozen=True)
class StreamConfig:
    """Where the homes come from; every field is drawn per home from these ranges."""

    area_m2: tuple[float, float] = (40.0, 200.0)  # free floor area
    rooms: tuple[int, int] = (2, 10)  # clipped to what the area can hold, see stream_world
    furniture_keep: tuple[float, float] = (0.4, 1.0)  # fraction of the generated furniture kept
    # Share of homes handed out as a SLAM map shows them (sim_bridge.worlds.scanned_map: turned,
    # ragged, cluttered), the kind of world a deployment loads. Drawn from its own generator,
    # so 0 gives exactly the homes of before.
    scan_share: float = 0.0
    episodes_per_world: int = 4  # a slot moves to a fresh home after this many episodes
    prefetch: int = 8  # homes generated ahead
    background: bool = True  # generate in a child process (False: inline, for tests)

    def __post_init__(self) -> None:
        lo, hi = self.area_m2
        if not 20.0 <= lo <= hi <= 400.0:
            raise ValueError(f"area_m2 must satisfy 20 <= lo <= hi <= 400, got {self.area_m2}")
        if not 1 <= self.rooms[0] <= self.rooms[1] <= 12:
            raise ValueError(f"rooms must satisfy 1 <= lo <= hi <= 12, got {self.rooms}")
        if not 0.0 <= self.furniture_keep[0] <= self.furniture_keep[1] <= 1.0:
            raise ValueError(f"furniture_keep must lie in [0, 1], got {self.furniture_keep}")
        if not 0.0 <= self.scan_share <= 1.0:
            raise ValueError(f"scan_share must lie in [0, 1], got {self.scan_share}")
        if self.episodes_per_world < 1 or self.prefetch < 1:
            raise ValueError("episodes_per_world and prefetch must be >= 1")


def _room_range(area: float, rooms: tuple[int, int]) -> tuple[int, int]:
    """Room counts a home of ``area`` m^2 can hold: 12-30 m^2 per room, as in real homes (and as
    the generator can build without growing the plan out of its area tolerance)."""
    lo = max(rooms[0], round(area / 30.0))
    hi = min(rooms[1], max(1, round(area / 12.0)))
    return (min(lo, hi), hi)


def stream_world(seed: int, cfg: StreamConfig) -> World:
    """The home a stream seed stands for (deterministic: the seed alone decides it)."""
    rng = np.random.default_rng([seed, 14])
    area = float(rng.uniform(*cfg.area_m2))
    lo, hi = _room_range(area, cfg.rooms)
    rooms = int(rng.integers(lo, hi + 1))
    keep = float(rng.uniform(*cfg.furniture_keep))
    world = generate_world(seed, target_area=area, rooms=rooms)
    furniture = [k for k, b in enumerate(world.boxes) if b.kind != "wall"]
    drop = set(rng.choice(furniture, size=round((1 - keep) * len(furniture)), replace=False))
    boxes = tuple(b for k, b in enumerate(world.boxes) if k not in drop)
    meta = {**world.meta, "stream": {"area_m2": area, "rooms": rooms, "furniture_keep": keep}}
    home = replace(world, boxes=boxes, meta=meta)
    if cfg.scan_share > 0.0 and np.random.default_rng([seed, 15]).random() < cfg.scan_share:
        scanned = scanned_world(home, seed, name=f"{home.name}-scan")
        scanned.meta["stream"] = meta["stream"]
        return scanned
    return home


def stream_seeds(seed: int) -> Iterator[int]:
    """Endless distinct seeds from STREAM_SEEDS in an order fixed by ``seed``."""
    rng = np.random.default_rng([seed, 1414])
    seen: set[int] = set()
    while len(seen) < len(STREAM_SEEDS):
        s = int(STREAM_SEEDS.start + rng.integers(len(STREAM_SEEDS)))
        if s not in seen:
            seen.add(s)
            yield s


def stream_homes(seed: int, cfg: StreamConfig) -> Iterator[World]:
    """The stream's homes in order, skipping seeds the generator cannot build at their size."""
    for s in stream_seeds(seed):
        try:
            yield stream_world(s, cfg)
        except ValueError:
            continue


def _produce(cfg: StreamConfig, seed: int, out: IO[str]) -> None:
    """Generate homes forever, one JSON line each; the reader's bounded queue paces it."""
    for world in stream_homes(seed, cfg):
        out.write(world.to_json() + "\n")
        out.flush()


class WorldStream:
    """Fresh homes on demand. Use as a context manager, or call :meth:`close`.

    The generator runs as ``python -m training.worlds.stream`` (a plain child process, so no
    ``if __name__ == "__main__"`` guard is needed in the caller's script, as multiprocessing's
    spawn would require), writing one home per line; a reader thread parses them into a queue
    of ``prefetch`` homes, and a full queue stalls the child through the pipe.
    """

    def __init__(self, cfg: StreamConfig, seed: int = 0) -> None:
        self.cfg, self.seed = cfg, seed
        self.taken = 0
        self._proc: subprocess.Popen[str] | None = None
        self._homes = stream_homes(seed, cfg)  # inline mode (background=False)
        self._queue: queue.Queue[World | None] = queue.Queue(maxsize=cfg.prefetch)
        if cfg.background:
            config = json.dumps(dataclasses.asdict(cfg))
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "training.worlds.stream", "--seed", str(seed), config],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            self._reader = threading.Thread(target=self._read, daemon=True, name="world-stream")
            self._reader.start()

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            self._queue.put(World.from_dict(json.loads(line)))
        self._queue.put(None)  # the child ended: tell a blocked take()

    def take(self, block: bool = False, timeout: float = 120.0) -> World | None:
        """The next home, or None when none is ready yet and ``block`` is False."""
        if self._proc is None:
            home = next(self._homes, None)
            self.taken += home is not None
            return home
        try:
            world = self._queue.get(block=block, timeout=timeout if block else None)
        except queue.Empty:
            if block:
                raise RuntimeError(f"no home from the world stream in {timeout:g} s") from None
            return None
        if world is None:
            err = self._proc.stderr.read()[-2000:] if self._proc.stderr else ""
            raise RuntimeError(f"the world-stream process ended: {err.strip()}")
        self.taken += 1
        return world

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()

    def __enter__(self) -> WorldStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.worlds.stream", description=__doc__)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("config", help="StreamConfig fields as JSON")
    args = p.parse_args(argv)
    fields = json.loads(args.config)
    cfg = StreamConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
    try:
        _produce(cfg, args.seed, sys.stdout)
    except (BrokenPipeError, KeyboardInterrupt):  # the reader went away: done
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(_main())

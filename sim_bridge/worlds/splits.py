"""World splits: which worlds training may use, which selection uses, which are for reporting.

The evaluation protocol (``docs/results.md``, "Protocol") rests on three disjoint sets:

* ``train``: procedural seeds ``TRAIN_SEEDS``. Trainers draw their worlds from here, and
  nothing else draws from it.
* ``val``: the fixed suite ``VAL_WORLDS`` (named ``val-00`` ...), plus the seed range
  ``VAL_SEEDS`` reserved for selection data (the PEW data set's held-out worlds live there).
  Every checkpoint choice, early stop, preset choice and tuning uses these.
* ``test``: the three named worlds mirroring the paper's scenes (``TEST_WORLDS``) and the
  ``procgen-test`` suite (``PROCGEN_TEST_WORLDS``, seeds ``TEST_SEEDS``), sized like real
  homes. They are for reporting only.

Named suites are fixed lists of (seed, target area, room count), so a name means one world on
every machine. This module has no dependencies, so everything (the world loader, the bridge,
training, evaluation) can import the one definition.
"""

from __future__ import annotations

from dataclasses import dataclass

TRAIN_SEEDS = range(1000, 900_000)
"""Procedural seeds training may use."""
VAL_SEEDS = range(900_000, 1_000_000)
"""Seeds reserved for selection: the val suite and held-out selection data (PEW data set)."""
TEST_SEEDS = range(2_000_000, 2_001_000)
"""Seeds of the procgen-test suite; no trainer or selection ever draws from here."""


@dataclass(frozen=True)
class NamedWorld:
    """A named world: a fixed seed and the size it is generated at."""

    seed: int
    area_m2: float
    rooms: int
    mirrors: str = ""  # for the three paper worlds: the iGibson scene it stands in for
    split: str = "test"
    # "plan": the generated home itself; "scan": that home as a SLAM map shows it
    # (sim_bridge.worlds.scanned_map: turned, rasterised, ragged, cluttered)
    style: str = "plan"


TEST_WORLDS: dict[str, NamedWorld] = {
    "test-a": NamedWorld(seed=102, area_m2=80.0, rooms=7, mirrors="Allensville"),
    "test-b": NamedWorld(seed=206, area_m2=62.0, rooms=4, mirrors="Bolton"),
    "test-c": NamedWorld(seed=309, area_m2=153.0, rooms=9, mirrors="Chireno"),
}


def _suite(
    prefix: str, first_seed: int, n: int, split: str, style: str = "plan"
) -> dict[str, NamedWorld]:
    """``n`` homes whose sizes spread evenly over 60-160 m^2 with 3-9 rooms.

    Rooms grow with the area (about one per 17 m^2, as in the paper's scenes: Bolton 62 m^2 / 4,
    Allensville 80 / 7, Chireno 154 / 9), offset by -1/0/+1 in turn so small homes with many
    rooms and large open ones are both in the suite.
    """
    out = {}
    for k in range(n):
        area = 60.0 + 100.0 * k / max(n - 1, 1)
        rooms = round(3 + 6 * (area - 60.0) / 100.0) + (k % 3 - 1)
        rooms = min(9, max(3, rooms))
        out[f"{prefix}-{k:02d}"] = NamedWorld(
            first_seed + k, round(area, 1), rooms, split=split, style=style
        )
    return out


VAL_WORLDS = _suite("val", VAL_SEEDS.start, 12, "val")
PROCGEN_TEST_WORLDS = _suite("procgen-test", TEST_SEEDS.start, 30, "test")
# Homes as SLAM maps show them (turned, ragged, cluttered): the kind of world a deployment
# loads, which no policy trained on. Their own seeds, inside their split's range.
VAL_SCAN_WORLDS = _suite("val-scan", VAL_SEEDS.start + 100, 12, "val", style="scan")
SCAN_TEST_WORLDS = _suite("scan-test", TEST_SEEDS.start + 100, 30, "test", style="scan")
NAMED_WORLDS: dict[str, NamedWorld] = {
    **TEST_WORLDS,
    **VAL_WORLDS,
    **PROCGEN_TEST_WORLDS,
    **VAL_SCAN_WORLDS,
    **SCAN_TEST_WORLDS,
}

SUITES: dict[str, tuple[str, ...]] = {
    "val": tuple(VAL_WORLDS),
    "procgen-test": tuple(PROCGEN_TEST_WORLDS),
    "val-scan": tuple(VAL_SCAN_WORLDS),
    "scan-test": tuple(SCAN_TEST_WORLDS),
}
"""Suites evaluate as one pooled entry (``--worlds val``): episode k of a suite of m worlds runs
in world k mod m, so 100 episodes spread evenly over the suite's homes."""

WORLD_GROUPS: dict[str, tuple[str, ...]] = {
    "test": ("test-a", "test-b", "test-c", "procgen-test"),
}
"""Shorthands that expand into several entries of ``--worlds``: ``test`` is the report set."""


def expand_entries(entries: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """``--worlds`` items with group shorthands expanded (``test`` -> its four entries)."""
    out: list[str] = []
    for e in entries:
        for item in WORLD_GROUPS.get(e, (e,)):
            if item not in out:
                out.append(item)
    return tuple(out)


def entry_worlds(entry: str) -> tuple[str, ...]:
    """The worlds an entry stands for: a suite's members, else the entry itself."""
    return SUITES.get(entry, (entry,))


def seed_split(seed: int) -> str:
    """'train', 'val' or 'test' for a procedural seed, 'other' outside every range."""
    if seed in TRAIN_SEEDS:
        return "train"
    if seed in VAL_SEEDS:
        return "val"
    if seed in TEST_SEEDS:
        return "test"
    return "other"


def name_split(name: str) -> str | None:
    """The split of a named world or suite, None for anything else."""
    if name in NAMED_WORLDS:
        return NAMED_WORLDS[name].split
    if name in SUITES:
        return NAMED_WORLDS[SUITES[name][0]].split
    return None

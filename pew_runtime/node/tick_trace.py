"""Where a scan's time goes inside the runtime: timestamps along the scan-driven LL tick.

``loops.ll_trace_file`` (off by default; ``pew-nav bench --trace`` sets it) makes the runtime
stamp ``time.monotonic_ns()`` at each stage of every LL tick a scan claims in zenoh's callback
thread, and write the rows at exit. Joined with the bench's own send and arrival times of the
same scan (``stage_table``) this splits ``e2e - zenoh_rtt`` into the runtime's pieces. Monotonic
clocks are shared by the processes of one machine, so the bench's and the runtime's stamps
compare directly.

A mark is one list store, a small fraction of the cheapest stage it marks.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

# In order along the tick; ``TickTrace.mark`` takes the index.
STAGES = (
    "arrived",  # zenoh's callback entered Python (the GIL taken)
    "decoded",  # CDR bytes -> Scan
    "stored",  # validated and stored as the newest sample
    "claimed",  # the LL loop gave this thread the tick
    "checked",  # beams pooled, contact and arrival checked (under the runtime's lock)
    "observed",  # subgoal and wheel speeds written into the observation
    "inferred",  # the LL network ran
    "published",  # cmd_wheels encoded and handed to zenoh
)
ARRIVED, DECODED, STORED, CLAIMED, CHECKED, OBSERVED, INFERRED, PUBLISHED = range(len(STAGES))


class TickTrace:
    """Rows of ``[scan stamp, t(stage) for each of STAGES]``, ns; a stage not reached is 0
    (a rotation subgoal never runs the network). Marks come from the one thread running the
    claimed tick; ticks never overlap (loops: one claim at a time)."""

    def __init__(self, capacity: int = 100_000) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.rows: list[tuple[float, list[int]]] = []
        self.dropped = 0  # ticks past capacity
        self._cur = [0] * len(STAGES)

    def begin(self) -> None:
        """A scan arrived: start a new row (an unfinished one is discarded)."""
        self._cur = [0] * len(STAGES)
        self._cur[ARRIVED] = time.monotonic_ns()

    def mark(self, stage: int) -> None:
        self._cur[stage] = time.monotonic_ns()

    def commit(self, stamp: float) -> None:
        """The claimed tick for the scan stamped ``stamp`` is done: keep its row if it
        published (a tick without a new scan, or an error before publishing, is not kept)."""
        if not self._cur[PUBLISHED]:
            return
        if len(self.rows) >= self.capacity:
            self.dropped += 1
            return
        self.rows.append((stamp, self._cur))
        self._cur = [0] * len(STAGES)

    def save(self, path: str | Path) -> None:
        data = {"stages": list(STAGES), "dropped": self.dropped, "rows": self.rows}
        Path(path).write_text(json.dumps(data))


def load(path: str | Path) -> tuple[list[str], list[tuple[float, list[int]]]]:
    data = json.loads(Path(path).read_text())
    if data.get("stages") != list(STAGES):
        raise ValueError(f"{path}: stages {data.get('stages')} are not {list(STAGES)}")
    return data["stages"], [(float(s), [int(t) for t in ts]) for s, ts in data["rows"]]


def stage_table(
    rows: list[tuple[float, list[int]]], sent_ns: dict[float, int], arrived_ns: dict[float, int]
) -> dict[str, Any]:
    """Per-stage durations (us, p50 / p90) over the scans that went through every stage,
    with the legs before and after the runtime: ``sent`` (the bench published the scan) ->
    ``arrived`` and ``published`` -> ``cmd arrived`` (back in the bench). ``rows`` keeps each
    joined scan, ``[stamp, sent ns, t(stage) ns ..., cmd arrived ns]``, for a closer look."""
    window = [(stamp, ts) for stamp, ts in rows if stamp in sent_ns]
    joined = [
        [stamp, sent_ns[stamp], *ts, arrived_ns[stamp]]
        for stamp, ts in window
        if all(ts) and stamp in arrived_ns
    ]
    names = ["sent", *STAGES, "cmd arrived"]
    # "of": the traced ticks of the bench's scans; the others did not run the LL network
    # (a rotation subgoal, no goal: zero command) or their command never came back.
    out: dict[str, Any] = {"n": len(joined), "of": len(window), "stages": {}}
    if not joined:
        return out
    t = np.asarray([row[1:] for row in joined], dtype=np.int64)
    d = np.diff(t, axis=1) * 1e-3
    for i in range(d.shape[1]):
        out["stages"][f"{names[i]} -> {names[i + 1]}"] = _p50_p90(d[:, i])
    out["rows"] = joined
    out["in_runtime"] = _p50_p90((t[:, 1 + PUBLISHED] - t[:, 1 + ARRIVED]) * 1e-3)
    return out


def _p50_p90(values: np.ndarray) -> dict[str, float]:
    return {"p50_us": float(np.percentile(values, 50)), "p90_us": float(np.percentile(values, 90))}

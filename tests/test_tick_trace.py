"""The LL tick's stage trace (``loops.ll_trace_file``, ``pew-nav bench --trace``): rows, the
file, the join with the bench's times, and a claimed tick in the runtime marking every stage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import OPEN_ROOM, SPEC, fake_runtime

from pew_runtime.node import tick_trace
from pew_runtime.node.config import LoopsConfig, RuntimeConfig
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.tick_trace import INFERRED, OBSERVED, PUBLISHED, STAGES, TickTrace
from pew_runtime.wire.codec import encode
from pew_runtime.wire.types import GoalPose, Image, Odometry, Scan


def test_rows_are_kept_only_for_ticks_that_published() -> None:
    trace = TickTrace(capacity=2)
    trace.begin()
    trace.mark(tick_trace.DECODED)
    trace.commit(0.1)  # never published (e.g. an error before the command): not kept
    assert trace.rows == []
    for stamp in (0.2, 0.3, 0.4):
        trace.begin()
        trace.mark(PUBLISHED)
        trace.commit(stamp)
    assert [s for s, _ in trace.rows] == [0.2, 0.3] and trace.dropped == 1
    first = trace.rows[0][1]
    assert first[tick_trace.ARRIVED] <= first[PUBLISHED] and first[tick_trace.DECODED] == 0
    with pytest.raises(ValueError, match="capacity"):
        TickTrace(capacity=0)


def test_file_round_trip_and_refusal_of_another_layout(tmp_path: Path) -> None:
    trace = TickTrace()
    trace.begin()
    trace.mark(PUBLISHED)
    trace.commit(1.25)
    trace.save(tmp_path / "t.json")
    stages, rows = tick_trace.load(tmp_path / "t.json")
    assert stages == list(STAGES) and rows == trace.rows
    data = json.loads((tmp_path / "t.json").read_text())
    data["stages"] = data["stages"][:-1]
    (tmp_path / "old.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="stages"):
        tick_trace.load(tmp_path / "old.json")


def test_stage_table_splits_each_scan_into_its_legs() -> None:
    # Scan k: sent at 1e6 k ns; stage i reached 10 (i + 1) us later + k ns; back 500 us after.
    n = len(STAGES)
    rows, sent, arrived = [], {}, {}
    for k in range(1, 6):
        t0 = 1_000_000 * k
        sent[k * 0.1] = t0
        rows.append((k * 0.1, [t0 + 10_000 * (i + 1) + k for i in range(n)]))
        arrived[k * 0.1] = t0 + 500_000
    rows.append((0.9, [1] * n))  # a scan the bench did not send in its window: left out
    rot = [7_000_000 + 10_000 * (i + 1) for i in range(n)]
    rot[OBSERVED] = rot[INFERRED] = 0  # a rotation subgoal: no network, counted, not joined
    sent[0.7] = 7_000_000
    arrived[0.7] = 7_500_000
    rows.append((0.7, rot))
    table = tick_trace.stage_table(rows, sent, arrived)
    assert table["n"] == 5 and table["of"] == 6
    legs = table["stages"]
    names = list(legs)
    assert names[0] == "sent -> arrived" and names[-1] == "published -> cmd arrived"
    assert len(legs) == n + 1
    assert legs["sent -> arrived"]["p50_us"] == pytest.approx(10.003)
    assert legs["decoded -> stored"]["p50_us"] == pytest.approx(10.0)
    assert legs["published -> cmd arrived"]["p50_us"] == pytest.approx(500 - 10 * n - 0.003)
    assert table["in_runtime"]["p50_us"] == pytest.approx(10.0 * (n - 1))
    assert [r[0] for r in table["rows"]] == [k * 0.1 for k in range(1, 6)]  # the joined scans
    assert table["rows"][0][1:] == [1_000_000, *rows[0][1], 1_500_000]
    assert tick_trace.stage_table([], sent, arrived) == {"n": 0, "of": 0, "stages": {}}


def test_a_claimed_runtime_tick_marks_every_stage_in_order(tmp_path: Path) -> None:
    """The scan's own thread claims the tick (as zenoh's callback does when the window is
    open): one row, stamped with the scan, every stage reached in order; the file at stop."""
    path = tmp_path / "trace.json"
    clock = FakeClock()
    rt, out = fake_runtime(clock, RuntimeConfig(loops=LoopsConfig(ll_trace_file=str(path))))
    inputs = rt.inputs
    inputs.goal.offer(GoalPose(0.0, 3.0, 0.0))
    inputs.odom.offer(Odometry(0.0, 0.0, 0.0, 0.0))
    inputs.image.offer(Image(0.0, np.zeros((128, 128, 3), np.uint8)))
    inputs.scan.offer_bytes(encode(Scan.for_spec(0.0, OPEN_ROOM, SPEC)))
    rt.pew_tick(0.0)
    rt.hl_tick(0.0)  # a grid subgoal (stub action 4): the tick runs the LL network
    assert rt.nav.subgoal is not None and rt.nav.subgoal.rotation is None
    # What start() wires for real time, with a loop whose window is always open.
    loop = rt.ll_loop
    loop.claim = lambda arrival: loop._tick(arrival, arrival, aligned=True, anchor=arrival)
    inputs.scan.on_arrival = rt._on_scan_arrival
    inputs.scan.trace = rt._tick_trace
    sent = len(out.of("cmd_wheels"))
    inputs.scan.offer_bytes(encode(Scan.for_spec(0.1, OPEN_ROOM, SPEC)))
    assert len(out.of("cmd_wheels")) == sent + 1
    rt.stop()
    _, rows = tick_trace.load(path)
    assert len(rows) == 1
    stamp, times = rows[0]
    assert stamp == pytest.approx(0.1)
    assert all(times) and times == sorted(times)

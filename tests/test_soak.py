"""Reliability suite, part 4: the soak. Closed-loop driving at real time for ``PEW_SOAK_S``
seconds (default 600): ``pew-nav sim`` (real-time bridge) and ``pew-nav run`` (the shipped
models) as separate processes over loopback zenoh, episodes started one after another through
the bridge's reset queryable.

Checked: the runtime's RSS (``/proc/PID/status`` VmRSS, sampled every 5 s after a warm-up of
60 s, or a third of a shorter run) grows by less than 5 %; the LL loop keeps its 10 Hz with
overruns within 0.5 % of its ticks (the bound docs/reliability.md states) and no loop errors;
both processes stay up; every episode started has a recorded outcome (written to
``soak_outcomes.json`` in the test's tmp dir, and to ``PEW_SOAK_JSON`` when set).

    PEW_SOAK_S=90 python -m pytest -m slow tests/test_soak.py   # a smoke run
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers import MODELS, spawn_bridge, spawn_runtime

from pew_runtime.wire.codec import decode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    check_network_rule,
    free_loopback_port,
    open_session,
    peer_connect,
)
from pew_runtime.wire.transport import zenoh_config as make_config
from pew_runtime.wire.types import DecodeError, Diagnostics, WheelCommand
from sim_bridge.stack.launch import Launcher

SOAK_S = float(os.environ.get("PEW_SOAK_S", "600"))
EPISODE_LIMIT_S = 40.0  # sim s: short episodes, so a soak sees many starts and endings
RSS_GROWTH_MAX = 0.05
OVERRUN_FRACTION_MAX = 0.005
SAMPLE_EVERY_S = 5.0

pytestmark = [pytest.mark.slow, pytest.mark.timeout(int(SOAK_S) + 300)]


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


class RuntimeDiagnostics:
    """The newest LL-loop and inputs figures from the runtime's diagnostics."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        self.lock = threading.Lock()
        self.ll: dict[str, str] = {}
        self.inputs: dict[str, str] = {}
        self.commands = 0
        self.messages = 0  # diagnostics messages heard
        session.declare_subscriber(keys(ns).diagnostics, self._on_diag)
        session.declare_subscriber(keys(ns).cmd_wheels, self._on_cmd)

    def _on_diag(self, sample: zenoh.Sample) -> None:
        try:
            diag = decode(Diagnostics, sample.payload.to_bytes())
        except DecodeError:
            return
        with self.lock:
            self.messages += 1
            for s in diag.status:
                if s.name == "pew_runtime: ll loop":
                    self.ll = dict(s.values)
                elif s.name == "pew_runtime: inputs":
                    self.inputs = dict(s.values)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        decode(WheelCommand, sample.payload.to_bytes())
        with self.lock:
            self.commands += 1


@pytest.mark.skipif(not (MODELS / "manifest.json").exists(), reason="no shipped models")
def test_soak_closed_loop_real_time(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    from sim_bridge.bridge import protocol as ep

    warmup = min(60.0, SOAK_S / 3)
    port = free_loopback_port()
    ns = f"soak{port}"
    conf = make_config(connect=peer_connect(port))
    assert check_network_rule(conf) == []
    episodes: list[dict[str, Any]] = []
    rss: list[tuple[float, int]] = []
    with Launcher() as launcher, open_session(conf) as session:
        bridge, runtime = spawn_bridge(launcher, port, ns), spawn_runtime(launcher, port, ns)
        diags = RuntimeDiagnostics(session, ns)
        launcher.wait_for(lambda: diags.commands > 0, "stack did not come up", 60)
        t0 = time.monotonic()
        next_sample = t0 + warmup
        end = t0 + SOAK_S
        started = 0
        while time.monotonic() < end:
            reply = ep.reset_episode(
                session,
                ep.ResetRequest(band=(2.0, 6.0), seed=started, time_limit_s=EPISODE_LIMIT_S),
                ns,
            )
            started += 1
            record: dict[str, Any] = {
                "episode": reply.episode,
                "euclidean_m": reply.euclidean_m,
                "geodesic_m": reply.geodesic_m,
                "outcome": None,
            }
            episodes.append(record)
            # Run the episode to its end even past the soak's end, so none is left unknown.
            while True:
                status = ep.episode_status(session, ns)
                if status.episode != reply.episode:
                    record["outcome"] = "lost"  # someone else reset the bridge: a failure
                    break
                if status.state.terminal:
                    record.update(
                        outcome=status.state.value,
                        time_s=round(status.time_s, 2),
                        path_length_m=round(status.path_length_m, 2),
                    )
                    break
                now = time.monotonic()
                if now >= next_sample:
                    rss.append((round(now - t0, 1), rss_kib(runtime.pid)))
                    next_sample += SAMPLE_EVERY_S
                assert bridge.running() and runtime.running(), "a process died"
                time.sleep(0.25)  # the episode's status and the RSS, polled in real time
        wall = time.monotonic() - t0
        heard = diags.messages
        # Two more diagnostics messages: the second was published after the soak's end.
        launcher.wait_for(lambda: diags.messages >= heard + 2, "no diagnostics after it", 10)
        with diags.lock:
            ll, inputs = dict(diags.ll), dict(diags.inputs)

    outcomes = {
        "soak_s": SOAK_S,
        "wall_s": round(wall, 1),
        "episodes_started": started,
        "episodes": episodes,
        "rss_kib": rss,
        "ll_loop": ll,
        "runtime_errors": inputs.get("errors"),
        "stale_stops": inputs.get("stale_stops"),
    }
    text = json.dumps(outcomes, indent=1)
    (tmp_path / "soak_outcomes.json").write_text(text)
    if os.environ.get("PEW_SOAK_JSON"):
        Path(os.environ["PEW_SOAK_JSON"]).write_text(text)

    recorded = json.loads((tmp_path / "soak_outcomes.json").read_text())
    assert len(recorded["episodes"]) == recorded["episodes_started"] == started >= 1
    assert all(e["outcome"] in ("arrived", "collision", "timeout") for e in episodes), episodes
    assert len(rss) >= 3, rss
    first = rss[0][1]
    growth = max(kib for _, kib in rss[len(rss) // 2 :]) / first - 1.0
    assert growth < RSS_GROWTH_MAX, f"runtime RSS grew {growth:.1%}: {rss}"
    ticks, overruns = int(ll["ticks"]), int(ll["overruns"])
    assert ticks >= 0.9 * 10 * SOAK_S
    assert overruns <= OVERRUN_FRACTION_MAX * ticks, ll
    assert 9.5 <= float(ll["rate_hz"]) <= 10.5, ll
    assert inputs.get("errors") == "0", inputs

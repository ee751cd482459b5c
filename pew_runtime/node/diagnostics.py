"""What the runtime reports: its state as numbers (:func:`snapshot`) and as a ROS
``diagnostic_msgs/DiagnosticArray`` (:func:`diagnostics_message`, published at 1 Hz).

State, loop rates/jitter/overruns, inference and data-age percentiles, message counts.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

from pew_runtime.node.navigator import NavState
from pew_runtime.wire.types import DiagnosticLevel, Diagnostics, DiagnosticStatus

if TYPE_CHECKING:
    from pew_runtime.node.runtime import Runtime

DIAGNOSTIC_PREFIX = "pew_runtime: "
RATE_WARN_FRACTION = 0.05  # a loop's 5 s rate this far from its target: diagnostics warn
# The runtime's event counters (Runtime.counts), reported in the "inputs" status.
RUNTIME_COUNTS = (
    "commands",
    "zero_commands",
    "goal_repeats",
    "goals_waiting_for_tf",
    "stale_stops",
    "ll_ticks_without_new_scan",
    "scans_skipped",
    "images_skipped",
    "pew_skipped",
    "hl_waiting_for_pew",
    "stalls",
    "errors",
    "sim_steps",
    "sim_odom_unsynced",
    "sim_undecodable_scans",
    "sim_image_unsynced",
    "prewarm_errors",
    "unencodable_stamps",
)


def snapshot(rt: Runtime) -> dict[str, Any]:
    """Everything diagnostics report, as numbers (seconds, counts)."""
    with rt._lock:
        nav = rt.nav
        sg = nav.subgoal or nav.last_subgoal
        navigation: dict[str, Any] = {
            "state": str(rt._state_locked()),
            "reason": nav.reason
            or (rt.stale_reason if nav.goal is not None else "")
            or rt.goals.problem,
            **nav.counts,
            "goal": None if nav.goal is None else tuple(float(v) for v in nav.goal),
            "subgoal_action": None if sg is None else sg.action,
            "subgoal_kind": None if sg is None else sg.kind,
            "subgoal_active": nav.subgoal is not None,
            "pew_age_s": math.nan if rt._pew is None else rt._now() - rt._pew[1],
            "goal_frame": rt.goals.frame,
            "goal_problem": rt.goals.problem,
            "no_turn_back": rt.no_turn_back,
        }
        if sg is not None and sg.rotation is not None:
            navigation["subgoal_rotation_rad"] = sg.rotation.relative
    # With decisions at subgoal end PEW and HL run inside the LL's ticks: no loops of their own.
    loops = [rt.ll_loop] + ([] if rt.decide_at_subgoal_end else [rt.pew_loop, rt.hl_loop])
    loops = [] if rt.sim else loops
    return {
        "navigation": navigation,
        "loops": {loop.name: loop.stats() for loop in loops},
        "inference": {
            role: (s.percentile(50), s.percentile(99)) for role, s in rt.inference.items()
        },
        "data_age": (rt.data_age.percentile(50), rt.data_age.percentile(99)),
        "inputs": {name: s.counts() for name, s in rt.inputs.streams().items()},
        "last_problem": {n: s.last_problem for n, s in rt.inputs.streams().items()},
        "counts": dict(rt.counts),
        "tf": {} if rt.inputs.tf is None else rt.inputs.tf.counts(),
        "last_error": rt.last_error,
        "sim": {
            "enabled": rt.sim,
            "pew_ticks": rt.lockstep.pew_schedule.ticks,
            "hl_ticks": rt.lockstep.hl_schedule.ticks,
        },
    }


def diagnostics_message(rt: Runtime) -> Diagnostics:
    snap = snapshot(rt)
    nav = snap["navigation"]
    state = nav["state"]
    level = {
        NavState.FAILED.value: DiagnosticLevel.ERROR,
        NavState.STALE.value: DiagnosticLevel.WARN,
    }.get(state, DiagnosticLevel.OK)
    statuses = [
        DiagnosticStatus(
            name=DIAGNOSTIC_PREFIX + "navigation",
            level=level,
            message=state + (f": {nav['reason']}" if nav["reason"] else ""),
            values={k: _fmt(v) for k, v in nav.items()},
        )
    ]
    for name, stats in snap["loops"].items():
        target = 1.0 / stats.period_s
        values = {
            "rate_hz": _fmt(stats.rate_hz),
            "rate_5s_hz": _fmt(stats.rate_recent_hz),
            "target_hz": _fmt(target),
            "ticks": str(stats.ticks),
            "overruns": str(stats.overruns),
            "missed": str(stats.missed),
            "jitter_p50_ms": _ms(stats.jitter_p50_s),
            "jitter_p99_ms": _ms(stats.jitter_p99_s),
            "jitter_max_ms": _ms(stats.jitter_max_s),
            "work_p50_ms": _ms(stats.work_p50_s),
            "work_p99_ms": _ms(stats.work_p99_s),
        }
        if name == "ll":
            values["aligned_ticks"] = str(stats.aligned)
            values["data_age_p50_ms"] = _ms(snap["data_age"][0])
            values["data_age_p99_ms"] = _ms(snap["data_age"][1])
        # A loop off its rate by more than 5 % over the last 5 s (the LL was trained at
        # the spec's) warns, whatever the cause: starved CPU, a stuck thread.
        # (After 2 s of ticks: the first lock-on to the scans may shift one tick.)
        off_rate = not abs(stats.rate_recent_hz - target) <= RATE_WARN_FRACTION * target
        off_rate = off_rate and stats.ticks * stats.period_s >= 2.0
        warn = stats.overruns > 0 or off_rate
        message = f"{stats.rate_hz:.1f} Hz, {stats.overruns} overruns"
        if off_rate:
            message = f"rate {stats.rate_recent_hz:.2f} Hz over 5 s, target {target:.4g} Hz; "
            message += f"{stats.overruns} overruns"
        statuses.append(
            DiagnosticStatus(
                name=f"{DIAGNOSTIC_PREFIX}{name} loop",
                level=DiagnosticLevel.WARN if warn else DiagnosticLevel.OK,
                message=message,
                values=values,
            )
        )
    statuses.append(
        DiagnosticStatus(
            name=DIAGNOSTIC_PREFIX + "inference",
            values={
                f"{role}_{q}_ms": _ms(v)
                for role, (p50, p99) in snap["inference"].items()
                for q, v in (("p50", p50), ("p99", p99))
            },
        )
    )
    inputs: dict[str, str] = {}
    bad = 0
    for name, counts in snap["inputs"].items():
        for key, value in counts.items():
            inputs[f"{name}_{key}"] = str(value)
        bad += counts["undecodable"] + counts["invalid"]
        if snap["last_problem"][name]:
            inputs[f"{name}_last_problem"] = snap["last_problem"][name]
    inputs.update({k: str(v) for k, v in snap["counts"].items()})
    inputs.update({f"tf_{k}": str(v) for k, v in snap["tf"].items()})
    if rt.inputs.tf is not None and rt.inputs.tf.last_problem:
        inputs["tf_last_problem"] = rt.inputs.tf.last_problem
    if snap["last_error"]:
        inputs["last_error"] = snap["last_error"]
    statuses.append(
        DiagnosticStatus(
            name=DIAGNOSTIC_PREFIX + "inputs",
            level=DiagnosticLevel.WARN if bad or snap["counts"]["errors"] else DiagnosticLevel.OK,
            message=f"{bad} bad messages, {snap['counts']['errors']} errors",
            values=inputs,
        )
    )
    stamp = rt._now() if rt.sim else time.time()
    return Diagnostics(stamp=max(0.0, stamp), status=statuses)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, tuple):
        return ", ".join(_fmt(v) for v in value)
    return "" if value is None else str(value)


def _ms(seconds: float) -> str:
    return "nan" if math.isnan(seconds) else f"{seconds * 1e3:.3f}"

"""What the runtime reports: its state as numbers (:func:`snapshot`) and as a ROS
``diagnostic_msgs/DiagnosticArray`` (:func:`diagnostics_message`, published at 1 Hz).

State, loop rates/jitter/overruns, inference and data-age percentiles, message counts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pew_runtime.node.navigator import NavState
from pew_runtime.wire.types import DiagnosticLevel, Diagnostics, DiagnosticStatus
from pew_runtime.wire.validate import clip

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
    "goals_dropped",
    "time_line_resets",
    "stale_stops",
    "ll_ticks_without_new_scan",
    "scans_skipped",
    "images_skipped",
    "image_conversion_errors",  # images the camera's thread could not decode or convert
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


@dataclass(frozen=True)
class NavigationView:
    """The runtime's navigation state as diagnostics report it, copied under the runtime's lock
    in one go (``Runtime.navigation_view``), so its fields agree with each other."""

    state: NavState  # STALE while navigating on stale inputs
    reason: str  # why the goal ended, or why the robot stands (stale inputs, a goal's TF)
    counts: dict[str, int]  # the navigator's (goals, decisions, subgoal ends, ...)
    goal: tuple[float, ...] | None
    subgoal_action: int | None  # of the current subgoal, or of the last one
    subgoal_kind: str | None
    subgoal_active: bool
    subgoal_rotation_rad: float | None  # a rotation subgoal's turn
    pew_age_s: float  # since the newest PEW values (nan: none yet)
    goal_frame: str
    goal_problem: str


def snapshot(rt: Runtime) -> dict[str, Any]:
    """Everything diagnostics report, as numbers (seconds, counts)."""
    view = rt.navigation_view()
    navigation: dict[str, Any] = {
        "state": str(view.state),
        "reason": view.reason,
        **view.counts,
        "goal": view.goal,
        "subgoal_action": view.subgoal_action,
        "subgoal_kind": view.subgoal_kind,
        "subgoal_active": view.subgoal_active,
        "pew_age_s": view.pew_age_s,
        "goal_frame": view.goal_frame,
        "goal_problem": view.goal_problem,
        "no_turn_back": rt.no_turn_back,
    }
    if view.subgoal_rotation_rad is not None:
        navigation["subgoal_rotation_rad"] = view.subgoal_rotation_rad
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
        "prewarm_last_error": rt.faults.last_prewarm_error,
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
            message=state + (f": {clip(nav['reason'])}" if nav["reason"] else ""),
            values={k: clip(_fmt(v)) for k, v in nav.items()},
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
            inputs[f"{name}_last_problem"] = clip(snap["last_problem"][name])
    inputs.update({k: str(v) for k, v in snap["counts"].items()})
    inputs.update({f"tf_{k}": str(v) for k, v in snap["tf"].items()})
    if rt.inputs.tf is not None and rt.inputs.tf.last_problem:
        inputs["tf_last_problem"] = clip(rt.inputs.tf.last_problem)
    if snap["last_error"]:
        inputs["last_error"] = clip(snap["last_error"])
    if snap["prewarm_last_error"]:
        inputs["prewarm_last_error"] = clip(snap["prewarm_last_error"])
    level = DiagnosticLevel.WARN if bad or snap["counts"]["errors"] else DiagnosticLevel.OK
    message = f"{bad} bad messages, {snap['counts']['errors']} errors"
    if refused := snap["tf"].get("static_refused", 0):
        # A peer tried to move a latched mount: the robot is not driven on it, but an operator
        # must hear of it.
        level = DiagnosticLevel.ERROR
        message += f"; {refused} tf_static changes refused (latched)"
    statuses.append(
        DiagnosticStatus(
            name=DIAGNOSTIC_PREFIX + "inputs", level=level, message=message, values=inputs
        )
    )
    stamp = rt.now() if rt.sim else time.time()
    return Diagnostics(stamp=max(0.0, stamp), status=statuses)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    if isinstance(value, tuple):
        return ", ".join(_fmt(v) for v in value)
    return "" if value is None else str(value)


def _ms(seconds: float) -> str:
    return "nan" if math.isnan(seconds) else f"{seconds * 1e3:.3f}"

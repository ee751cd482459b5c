"""The valid range of every numeric ``pew-nav run`` setting, checked before anything starts.

``config.py`` refuses values that are not numbers, not finite, or not positive. This module adds
the upper (and sensible lower) bounds, which depend on the spec the models were trained for and on
the machine. Without them a PEW loop at 1 GHz burns most of a core, ``models.threads = 100000``
hangs the start, ``stats_window = 1e13`` asks for terabytes, a rate of ``1e-300`` Hz kills its loop
with an OverflowError, and ``scan_timeout_s = 1e9`` silently switches off the stale-scan stop.
:func:`limits` is the table (``docs/runtime.md``, "Valid ranges", prints the same ranges);
:func:`check_limits` raises :class:`~pew_runtime.node.config.ConfigError` naming the key, the range
and the value.

Watchdog timeouts are held to a few control periods (a stop must follow stale data quickly);
``watchdog.long_timeouts = true`` allows up to :data:`LONG_TIMEOUT_S` for a robot whose sensors
are known to pause (say, a lidar that drops out while its motor spins up).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from pew_runtime.contract.spec import Spec
from pew_runtime.node.config import ConfigError, RuntimeConfig

THREADS_PER_CPU = 4  # models.threads at most this many per CPU the process may use
MAX_STATS_WINDOW = 100_000  # samples per percentile window (a few MB over every loop)
WATCHDOG_PERIODS = 10  # watchdog timeouts at most this many periods of their stream
LONG_TIMEOUT_S = 60.0  # ... or this long with watchdog.long_timeouts
MAX_SYNC_TIMEOUT_S = 10.0
MAX_PEW_AGE_S = 10.0


@dataclass(frozen=True)
class Limit:
    key: str
    lo: float
    hi: float
    unit: str
    why: str
    lo_open: bool = False  # lo itself not allowed

    def allows(self, value: float) -> bool:
        above = value > self.lo if self.lo_open else value >= self.lo
        return math.isfinite(value) and above and value <= self.hi

    def describe(self) -> str:
        left = "(" if self.lo_open else "["
        return f"{left}{self.lo:g}, {self.hi:g}] {self.unit}".rstrip()


def cpu_count() -> int:
    """CPUs this process may run on (its affinity), not the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def limits(cfg: RuntimeConfig, spec: Spec) -> list[Limit]:
    """Every numeric setting's range under ``spec`` (some depend on another setting)."""
    ll_hz = spec.control.ll_rate_hz
    t = 1.0 / ll_hz
    scan_t, camera_t = 1.0 / spec.lidar.rate_hz, 1.0 / spec.camera.rate_hz
    long = cfg.watchdog.long_timeouts

    def watchdog(name: str, lo: float, period: float, what: str) -> Limit:
        hi = LONG_TIMEOUT_S if long else WATCHDOG_PERIODS * period
        why = f"at most {WATCHDOG_PERIODS} {what} periods unless watchdog.long_timeouts"
        return Limit(f"watchdog.{name}", lo, hi, "s", why)

    return [
        Limit(
            "models.threads",
            1,
            THREADS_PER_CPU * cpu_count(),
            "",
            f"at most {THREADS_PER_CPU} per CPU this process may use ({cpu_count()})",
        ),
        Limit(
            "loops.pew_rate_hz",
            1.0 / cfg.navigation.pew_max_age_s,
            ll_hz,
            "Hz",
            "no faster than the LL; often enough that PEW values stay within "
            "navigation.pew_max_age_s (else the HL never decides)",
        ),
        Limit("loops.hl_rate_hz", 0.5, ll_hz, "Hz", "no faster than the LL"),
        Limit("loops.diagnostics_rate_hz", 0.1, ll_hz, "Hz", "no faster than the LL"),
        Limit(
            "loops.align_early_s + loops.align_slack_s",
            0.0,
            t / 2,
            "s",
            "the claim window, at most half an LL period: the LL's rate guarantee "
            "(docs/runtime.md section 2) needs window + phase budget below one period",
        ),
        Limit("loops.align_early_s", 0.0, t / 2, "s", "part of the claim window"),
        Limit("loops.align_slack_s", 0.0, t / 2, "s", "part of the claim window"),
        Limit("loops.ll_prewarm_s", 0.0, cfg.loops.align_early_s, "s", "within the window"),
        Limit("loops.ll_spin_s", 0.0, min(0.05, t / 2), "s", "a core busy this long a period"),
        Limit("loops.ll_rewarm_s", 0.0, 0.05, "s", ""),
        Limit("loops.stats_window", 2, MAX_STATS_WINDOW, "samples", "memory per loop"),
        Limit("loops.gil_switch_interval_s", 1e-5, 0.05, "s", "Python's default is 0.005"),
        watchdog("scan_timeout_s", scan_t, scan_t, "lidar"),
        watchdog("odom_timeout_s", t, t, "LL"),
        watchdog("stall_timeout_s", 1.5 * t, t, "LL"),  # a command is due every period
        watchdog("image_timeout_s", camera_t, camera_t, "camera"),
        Limit(
            "inputs.stamp_window_s",
            0.1,
            3600.0,
            "s",
            "a stamp this far off its topic's time line is refused",
        ),
        Limit("navigation.pew_max_age_s", 0.0, MAX_PEW_AGE_S, "s", "", lo_open=True),
        Limit(
            "navigation.contact_distance_m",
            0.0,
            spec.lidar.range_max,
            "m",
            "0 turns the check off; beyond the lidar's range every scan is contact",
        ),
        Limit("sim.sync_timeout_s", 0.0, MAX_SYNC_TIMEOUT_S, "s", "", lo_open=True),
        # The DWA controller (navigation.controller = "dwa"): its rollouts cost
        # wheel_samples^2 * horizon_s / step_s steps per tick, so those are bounded too.
        Limit("dwa.wheel_accel", 0.0, 1000.0, "rad/s^2", "", lo_open=True),
        Limit("dwa.horizon_s", 0.0, 5.0, "s", "rollout length", lo_open=True),
        Limit("dwa.step_s", 0.01, cfg.dwa.horizon_s, "s", "at most 500 steps per rollout"),
        Limit("dwa.margin", 0.0, 1.0, "m", ""),
        Limit("dwa.clearance_cap", 0.0, spec.lidar.range_max, "m", "", lo_open=True),
        *(
            Limit(f"dwa.{w}", 0.0, 100.0, "", "a score weight")
            for w in ("heading", "progress", "clearance", "speed")
        ),
        Limit("dwa.wheel_samples", 3, 41, "", "per wheel"),
        Limit("dwa.sector_points", 1, 9, "", ""),
        # ROS 2 integration (docs/ros2.md): the lidar's mount on base_link, the TF buffer, the
        # rmw_zenoh domain.
        Limit("sensors.lidar_x", -10.0, 10.0, "m", "a mount on the robot"),
        Limit("sensors.lidar_y", -10.0, 10.0, "m", "a mount on the robot"),
        Limit("sensors.lidar_yaw", -2 * math.pi, 2 * math.pi, "rad", ""),
        Limit("sensors.image_max_pixels", 1, 1 << 28, "", "a 4K frame is 8.3 M; 1 << 28 = 268 M"),
        Limit("tf.buffer_s", 0.0, 60.0, "s", "moving transforms kept", lo_open=True),
        Limit("zenoh.domain_id", 0, 232, "", "ROS 2's valid domain IDs"),
        Limit("zenoh.type_hash_wait_s", 0.1, 60.0, "s", "the robot's tokens, asked for once"),
    ]


def _value(cfg: RuntimeConfig, spec: Spec, key: str) -> float | None:
    if key == "loops.align_early_s + loops.align_slack_s":
        return cfg.loops.align_early_s + cfg.loops.align_slack_s
    section, name = key.split(".")
    value = getattr(getattr(cfg, section), name)
    if value is None:  # a default taken from the spec or the robot
        if key == "loops.pew_rate_hz":
            return spec.control.pew_rate_hz
        if key == "loops.hl_rate_hz":
            return spec.control.hl_rate_hz
        if key == "navigation.contact_distance_m":
            return spec.robot.body_radius
        return None
    return float(value)


def check_limits(cfg: RuntimeConfig, spec: Spec) -> None:
    """Raise :class:`ConfigError` for the first setting outside its range."""
    for limit in limits(cfg, spec):
        value = _value(cfg, spec, limit.key)
        if value is not None and not limit.allows(value):
            why = f" ({limit.why})" if limit.why else ""
            raise ConfigError(f"{limit.key} must be in {limit.describe()}{why}, got {value:g}")

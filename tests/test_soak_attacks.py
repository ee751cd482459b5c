"""Every attack on the robot's boundary in turn against one live ``pew-nav run``, from a fake
robot of our own that uses none of the runtime's code (``tests/outside_robot.py``).

The soak (``slow``) runs :data:`outside_robot.ATTACKS` round after round for
``PEW_ATTACK_SOAK_S`` seconds (default 600; at least one round) and checks: the command rate
10 Hz within 1 % and no gap between two wheel commands over 250 ms outside the windows where the
robot must stop; the runtime's VmRSS between the attacks within 30 MiB of its value after the
warm-up (inside a window, 12 MiB more: three copies of the largest message sent); every command
finite and within the wheel limit; the runtime's log under 20 KB; each diagnostics message under
20 KB; and each attack window's verdict in the runtime's diagnostics counters. The figures go to
``PEW_ATTACK_SOAK_JSON`` when set.

    PEW_ATTACK_SOAK_S=60 PEW_ATTACK_SOAK_JSON=f.json \
        python -m pytest -m slow tests/test_soak_attacks.py

The fast tests hold the outside robot to being outside: it imports nothing of the project, and
what it sends and reads is what the runtime's own codec makes of it.
"""

from __future__ import annotations

import ast
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import outside_robot as outside
import pytest
from helpers import MODELS

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.wire.codec import decode, encode
from pew_runtime.wire.types import (
    DiagnosticLevel,
    Diagnostics,
    DiagnosticStatus,
    GoalPose,
    Image,
    Odometry,
    Scan,
    TFMessage,
    WheelCommand,
)
from pew_runtime.wire.validate import validate_scan

SOAK_S = float(os.environ.get("PEW_ATTACK_SOAK_S", "600"))
RATE_TOLERANCE = 0.01
MAX_GAP_S = 0.25  # the watchdog's stall bound
RSS_BAND_KIB = 30 * 1024  # between the attacks, against the value after the warm-up
RSS_MESSAGE_KIB = 3 * 4 * 1024  # inside a window: the 4 MB goal, held three times over at most
LOG_MAX_BYTES = 20_000
DIAG_MAX_BYTES = 20_000
PROJECT = {"pew_runtime", "sim_bridge", "training", "export", "benchmarks", "helpers"}


def test_the_outside_robot_uses_none_of_the_projects_code() -> None:
    tree = ast.parse(Path(outside.__file__).read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots.add((node.module or "").split(".")[0])
    assert not roots & PROJECT, roots & PROJECT
    assert roots - set(sys.stdlib_module_names) <= {"numpy", "zenoh", "rosbags", "__future__"}


def test_the_outside_robots_numbers_are_the_specs() -> None:
    lidar, robot = DEFAULT_SPEC.lidar, DEFAULT_SPEC.robot
    assert outside.BEAMS == lidar.beams
    assert math.isclose(outside.ANGLE_MIN, lidar.angle_min)
    assert math.isclose(outside.ANGLE_INC, lidar.angle_increment)
    assert (outside.RANGE_MIN, outside.RANGE_MAX) == (lidar.range_min, lidar.range_max)
    assert outside.CAMERA == (DEFAULT_SPEC.camera.height, DEFAULT_SPEC.camera.width)
    assert outside.MAX_WHEEL_SPEED == robot.max_wheel_speed
    assert outside.LL_HZ == DEFAULT_SPEC.control.ll_rate_hz


def test_what_the_outside_robot_sends_is_what_the_runtime_reads() -> None:
    s = decode(Scan, outside.restamp(outside.scan(0.0, outside.ROOM), 12.5))
    assert s.stamp == 12.5 and s.frame_id == "laser" and validate_scan(s, DEFAULT_SPEC) == []
    o = decode(Odometry, outside.odometry(3.25, 1.0, -2.0, 0.5))
    assert (o.stamp, o.x, o.y) == (3.25, 1.0, -2.0) and math.isclose(o.yaw, 0.5)
    i = decode(Image, outside.image(1.0))
    assert i.data.shape == (128, 128, 3) and i.encoding == "rgb8"
    g = decode(GoalPose, outside.goal(5.0, 50.0, 1.0, frame="map"))
    assert (g.x, g.y, g.frame_id) == (50.0, 1.0, "map")
    tf = decode(TFMessage, outside.tf_message([(1.0, "base_link", "laser", math.pi)]))
    t = tf.transforms[0]
    assert (t.frame_id, t.child_frame_id) == ("base_link", "laser") and math.isclose(
        abs(t.yaw), math.pi
    )
    stamp, left, right = outside.wheels(encode(WheelCommand(2.5, 1.5, -3.0)))
    assert (stamp, left, right) == (2.5, 1.5, -3.0)
    status = DiagnosticStatus(
        name="pew_runtime: inputs", level=DiagnosticLevel.ERROR, message="m", values={"a": "1"}
    )
    parsed = outside.diagnostics(encode(Diagnostics(1.0, [status])))
    assert parsed == {"pew_runtime: inputs": (2, "m", {"a": "1"})}


@pytest.mark.slow
@pytest.mark.timeout(int(SOAK_S) + 300)
@pytest.mark.skipif(not (MODELS / "manifest.json").exists(), reason="no shipped models")
def test_every_attack_in_turn_against_one_runtime(tmp_path: Path) -> None:
    report = outside.run_soak(SOAK_S, MODELS, tmp_path / "runtime.log")
    text = json.dumps(report, indent=1)
    (tmp_path / "attack_soak.json").write_text(text)
    if os.environ.get("PEW_ATTACK_SOAK_JSON"):
        Path(os.environ["PEW_ATTACK_SOAK_JSON"]).write_text(text)

    failed = [(w["round"], w["attack"], w["problems"]) for w in report["failed_windows"]]
    assert not failed, failed
    assert {w["attack"] for w in report["windows"]} == {a.name for a in outside.ATTACKS}
    driving = report["outside_stop_windows"]
    assert abs(driving["rate_hz"] / outside.LL_HZ - 1.0) <= RATE_TOLERANCE, driving
    assert driving["max_gap_s"] <= MAX_GAP_S, driving
    assert report["all_finite_within_limit"], report["max_abs_wheel"]
    assert report["bad_replies"] == 0
    start = report["rss_start_kib"]
    steady = [report[f"rss_between_attacks_{m}_kib"] - start for m in ("min", "max")]
    assert report["rss_samples_between_attacks"] >= 10
    assert max(abs(k) for k in steady) <= RSS_BAND_KIB, steady
    peak = report["rss_max_kib"] - start
    assert peak <= RSS_BAND_KIB + RSS_MESSAGE_KIB, peak
    assert report["log_bytes"] < LOG_MAX_BYTES, report["log_tail"]
    assert report["diagnostics_max_bytes"] < DIAG_MAX_BYTES
    assert report["runtime_exit"] == 0, report["log_tail"]
    stop_windows = [w for w in report["windows"] if w["stop"]]
    assert all(w["first_zero_after_s"] is not None for w in stop_windows)
    assert np.isfinite(report["max_abs_wheel"])

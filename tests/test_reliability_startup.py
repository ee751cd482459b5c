"""Reliability suite, part 3: startup faults through the ``pew-nav run`` process.

Each broken start (a model file missing, truncated, of the wrong role or for another spec; a
bad config value) must end with one clear line naming the problem, a non-zero exit status
(1: models refused, 2: bad command line or config) and **nothing published**: the test's
session, which every attempt connects to, hears no sample on any key during the attempt.
A control run with the good models proves the listener would have heard them.

``test_model_loader.py`` covers the loader's refusals as Python exceptions and
``test_runtime.py`` three of them through ``run_cli.main`` in-process; here every case is the
real command in its own process. All attempts run concurrently (they are independent), which
keeps this file to a few seconds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from pew_runtime.contract.models import MANIFEST_NAME
from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.wire.transport import (
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from sim_bridge.stack.launch import Launcher

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "models"


@dataclass(frozen=True)
class Case:
    name: str
    setup: Callable[[Path, Path], list[str]]  # (good model dir, scratch dir) -> extra argv
    rc: int
    message: str  # must appear in stderr


def _copy_models(good: Path, dst: Path) -> Path:
    shutil.copytree(good, dst)
    return dst


def _rewrite_manifest(root: Path, file: str, **changes: object) -> None:
    """Make the manifest agree with a changed file (so the damage reaches the loader)."""
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    data = (root / file).read_bytes()
    for entry in manifest["models"]:
        if entry["file"] == file:
            entry.update(size=len(data), sha256=hashlib.sha256(data).hexdigest(), **changes)
    (root / MANIFEST_NAME).write_text(json.dumps(manifest))


def missing_file(good: Path, tmp: Path) -> list[str]:
    root = _copy_models(good, tmp / "m")
    (root / "ll.onnx").unlink()
    return ["--models", str(root)]


def no_manifest(good: Path, tmp: Path) -> list[str]:
    root = _copy_models(good, tmp / "m")
    (root / MANIFEST_NAME).unlink()
    return ["--models", str(root)]


def truncated_stale_manifest(good: Path, tmp: Path) -> list[str]:
    root = _copy_models(good, tmp / "m")
    data = (root / "ll.onnx").read_bytes()
    (root / "ll.onnx").write_bytes(data[: len(data) // 2])
    return ["--models", str(root)]


def truncated_consistent_manifest(good: Path, tmp: Path) -> list[str]:
    # Truncated and re-listed (a copy tool that also rewrote the manifest): the ONNX parser
    # has to notice.
    root = _copy_models(good, tmp / "m")
    data = (root / "ll.onnx").read_bytes()
    (root / "ll.onnx").write_bytes(data[: len(data) // 2])
    _rewrite_manifest(root, "ll.onnx")
    return ["--models", str(root)]


def wrong_role(good: Path, tmp: Path) -> list[str]:
    # The HL network filed as the LL (right name, right manifest entry, wrong model inside).
    root = _copy_models(good, tmp / "m")
    shutil.copy(root / "pew_hrl.onnx", root / "ll.onnx")
    _rewrite_manifest(root, "ll.onnx")
    return ["--models", str(root)]


def mismatched_spec(good: Path, tmp: Path) -> list[str]:
    other = dataclasses.replace(
        DEFAULT_SPEC, lidar=dataclasses.replace(DEFAULT_SPEC.lidar, range_max=8.0)
    )
    spec = tmp / "robot_spec.json"
    spec.write_text(other.to_json())
    config = tmp / "robot.toml"
    config.write_text(f'spec_file = "{spec}"\n')
    return ["--models", str(good), "--config", str(config)]


def _config(text: str) -> Callable[[Path, Path], list[str]]:
    def setup(good: Path, tmp: Path) -> list[str]:
        path = tmp / "bad.toml"
        path.write_text(text)
        return ["--models", str(good), "--config", str(path)]

    return setup


def missing_config(good: Path, tmp: Path) -> list[str]:
    return ["--models", str(good), "--config", str(tmp / "nope.toml")]


def bad_duration(good: Path, tmp: Path) -> list[str]:
    return ["--models", str(good), "--duration", "-1"]


def _config_bytes(data: bytes) -> Callable[[Path, Path], list[str]]:
    def setup(good: Path, tmp: Path) -> list[str]:
        path = tmp / "bad.toml"
        path.write_bytes(data)
        return ["--models", str(good), "--config", str(path)]

    return setup


def _args(*argv: str) -> Callable[[Path, Path], list[str]]:
    return lambda good, tmp: ["--models", str(good), *argv]


def _zenoh_file(text: str, via: str) -> Callable[[Path, Path], list[str]]:
    def setup(good: Path, tmp: Path) -> list[str]:
        path = tmp / "zenoh.json5"
        path.write_text(text)
        if via == "flag":
            return ["--models", str(good), "--zenoh-config", str(path)]
        (tmp / "z.toml").write_text(f'[zenoh]\nconfig_file = "{path}"\n')
        return ["--models", str(good), "--config", str(tmp / "z.toml")]

    return setup


def _manifest_entry(**changes: object) -> Callable[[Path, Path], list[str]]:
    def setup(good: Path, tmp: Path) -> list[str]:
        root = _copy_models(good, tmp / "m")
        manifest = json.loads((root / MANIFEST_NAME).read_text())
        entry = next(e for e in manifest["models"] if e["file"] == "ll.onnx")
        entry.update(changes)
        (root / MANIFEST_NAME).write_text(json.dumps(manifest))
        return ["--models", str(root)]

    return setup


def manifest_escapes(good: Path, tmp: Path) -> list[str]:
    # A manifest naming a file outside its directory, which exists and matches its listing:
    # only the path itself can refuse it.
    root = _copy_models(good, tmp / "m")
    outside = tmp / "x.onnx"
    shutil.copy(root / "ll.onnx", outside)
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    for entry in manifest["models"]:
        if entry["file"] == "ll.onnx":
            entry["file"] = "../x.onnx"
    (root / MANIFEST_NAME).write_text(json.dumps(manifest))
    return ["--models", str(root)]


def spec_not_utf8(good: Path, tmp: Path) -> list[str]:
    (tmp / "s.json").write_bytes(b"\xff{")
    return _config(f'spec_file = "{tmp / "s.json"}"\n')(good, tmp)


def config_fifo(good: Path, tmp: Path) -> list[str]:
    # Opening a FIFO for reading waits for a writer: without O_NONBLOCK the start hangs.
    path = tmp / "fifo.toml"
    os.mkfifo(path)
    return ["--models", str(good), "--config", str(path)]


def config_too_large(good: Path, tmp: Path) -> list[str]:
    path = tmp / "big.toml"
    path.write_text("# padding\n" * 220_000)  # 2.1 MiB of comments: valid TOML
    return ["--models", str(good), "--config", str(path)]


def manifest_dev_zero(good: Path, tmp: Path) -> list[str]:
    root = _copy_models(good, tmp / "m")
    (root / MANIFEST_NAME).unlink()
    (root / MANIFEST_NAME).symlink_to("/dev/zero")
    return ["--models", str(root)]


def control(good: Path, tmp: Path) -> list[str]:
    return ["--models", str(good), "--duration", "1.5"]


CASES = [
    Case("model_file_missing", missing_file, 1, "ll.onnx is listed in manifest.json but missing"),
    Case("manifest_missing", no_manifest, 1, "no manifest.json"),
    Case("truncated_model", truncated_stale_manifest, 1, "ll.onnx does not match manifest.json"),
    Case("truncated_model_relisted", truncated_consistent_manifest, 1, "truncated or damaged"),
    Case("wrong_role", wrong_role, 1, "is a 'hl' model, expected a 'll' model"),
    Case(
        "mismatched_spec",
        mismatched_spec,
        1,
        "different spec (runtime != model): lidar.range_max: 8.0 != 5.6",
    ),
    Case(
        "config_unknown_key",
        _config("[watchdog]\nscan_timout_s = 1\n"),
        2,
        "unknown config key(s): watchdog.scan_timout_s",
    ),
    Case(
        "config_negative_timeout",
        _config("[watchdog]\nscan_timeout_s = -0.5\n"),
        2,
        "watchdog.scan_timeout_s must be a finite number > 0",
    ),
    Case(
        "config_nan_rate",
        _config("[loops]\npew_rate_hz = nan\n"),
        2,
        "loops.pew_rate_hz must be a finite number > 0",
    ),
    Case(
        "config_wrong_type", _config('[models]\nthreads = "two"\n'), 2, "models.threads must be int"
    ),
    Case(
        "config_bad_dtype",
        _config('[models]\ndtype = "fp16"\n'),
        2,
        "models.dtype must be 'fp32' or 'int8'",
    ),
    Case("config_bad_namespace", _config('namespace = "robot 0"\n'), 2, "namespace"),
    Case("config_not_toml", _config("[watchdog\n"), 2, "is not valid TOML"),
    Case("config_missing_file", missing_config, 2, "cannot read config"),
    Case(
        "config_spec_file_missing",
        _config('spec_file = "/nonexistent/spec.json"\n'),
        2,
        "spec_file /nonexistent/spec.json",
    ),
    Case("bad_duration", bad_duration, 2, "--duration must be > 0"),
    # Issue 12, defect 4: each of these used to end in a traceback or a misleading message.
    Case("config_cpus_scalar", _config("[loops]\ncpus = 5\n"), 2, "loops.cpus must be"),
    Case("config_connect_scalar", _config("[zenoh]\nconnect = 5\n"), 2, "zenoh.connect must be"),
    Case("config_not_utf8", _config_bytes(b'namespace = "\xff\xfe"\n'), 2, "is not UTF-8"),
    Case("spec_file_not_utf8", spec_not_utf8, 2, "s.json is not UTF-8 text"),
    Case(
        "zenoh_config_flag_missing",
        _args("--zenoh-config", "/nonexistent/zenoh.json5"),
        2,
        "zenoh.config_file /nonexistent/zenoh.json5: no such file",
    ),
    Case(
        "zenoh_config_key_missing",
        _config('[zenoh]\nconfig_file = "/nonexistent/z.json5"\n'),
        2,
        "zenoh.config_file /nonexistent/z.json5: no such file",
    ),
    Case(
        "zenoh_config_flag_malformed",
        _zenoh_file("{ bad json5", "flag"),
        2,
        "zenoh.json5 is not a valid zenoh config",
    ),
    Case(
        "zenoh_config_key_malformed",
        _zenoh_file('{ "mode": 5 }', "key"),
        2,
        "zenoh.json5 is not a valid zenoh config",
    ),
    Case("connect_garbage", _args("--connect", "garbage"), 2, "zenoh.connect endpoint 'garbage'"),
    Case("listen_garbage", _args("--listen", "garbage"), 2, "zenoh.listen endpoint 'garbage'"),
    Case(
        "stats_window_huge",
        _config("[loops]\nstats_window = 10000000000000\n"),
        2,
        "loops.stats_window must be in [2, 100000]",
    ),
    Case(
        "pew_rate_tiny",
        _config('[loops]\npew_rate_hz = 1e-300\n[navigation]\ndecisions = "schedule"\n'),
        2,
        "loops.pew_rate_hz must be in [1, 10] Hz",
    ),
    Case(
        "hl_rate_tiny",
        _config('[loops]\nhl_rate_hz = 1e-300\n[navigation]\ndecisions = "schedule"\n'),
        2,
        "loops.hl_rate_hz must be in [0.5, 10] Hz",
    ),
    Case(
        "pew_rate_without_its_loop",
        _config("[loops]\npew_rate_hz = 2.0\npew_cpus = [0]\n"),
        2,
        "loops.pew_rate_hz, loops.pew_cpus set, but with navigation.decisions = 'subgoal-end'",
    ),
    Case(
        "moved_sim_decisions",
        _config('[sim]\ndecisions = "schedule"\n'),
        2,
        "sim.decisions is now navigation.decisions",
    ),
    Case(
        "diagnostics_rate_tiny",
        _config("[loops]\ndiagnostics_rate_hz = 1e-300\n"),
        2,
        "loops.diagnostics_rate_hz must be in",
    ),
    Case(
        "threads_float_huge",
        _config("[models]\nthreads = 1e20\n"),
        2,
        "models.threads must be int, got 1e+20",
    ),
    Case(
        "threads_int_huge",
        _config("[models]\nthreads = 100000000000000000000\n"),
        2,
        "models.threads must be in [1, ",
    ),
    # Defect 5: no upper bounds.
    Case(
        "pew_rate_huge",
        _config('[loops]\npew_rate_hz = 1e9\n[navigation]\ndecisions = "schedule"\n'),
        2,
        "loops.pew_rate_hz must be in [1, 10] Hz",
    ),
    Case("threads_100000", _config("[models]\nthreads = 100000\n"), 2, "models.threads must be"),
    Case(
        "scan_timeout_huge",
        _config("[watchdog]\nscan_timeout_s = 1e9\n"),
        2,
        "watchdog.scan_timeout_s must be in [0.1, 1] s",
    ),
    Case(
        "scan_timeout_huge_even_with_the_flag",
        _config("[watchdog]\nlong_timeouts = true\nscan_timeout_s = 1e9\n"),
        2,
        "watchdog.scan_timeout_s must be in [0.1, 60] s",
    ),
    Case(
        "align_window_too_wide",
        _config("[loops]\nalign_early_s = 0.04\nalign_slack_s = 0.04\nll_prewarm_s = 0.002\n"),
        2,
        "loops.align_early_s + loops.align_slack_s must be in [0, 0.05] s",
    ),
    Case(
        "contact_distance_huge",
        _config("[navigation]\ncontact_distance_m = 1e9\n"),
        2,
        "navigation.contact_distance_m must be in [0, 5.6] m",
    ),
    Case(
        "dwa_horizon_huge",
        _config('[navigation]\ncontroller = "dwa"\n[dwa]\nhorizon_s = 1e9\n'),
        2,
        "dwa.horizon_s must be in (0, 5] s",
    ),
    # The manifest (exit 1: the models are refused, as for every other manifest fault).
    Case(
        "manifest_file_not_string",
        _manifest_entry(file=5),
        1,
        "models entry 'file' must be a str, got 5",
    ),
    Case(
        "manifest_role_list",
        _manifest_entry(role=["ll"]),
        1,
        "models entry 'role' must be a str, got ['ll']",
    ),
    # Defect 7: a manifest path out of the models directory.
    Case("manifest_path_escapes", manifest_escapes, 1, "models entry file '../x.onnx' is outside"),
    Case(
        "manifest_path_absolute",
        _manifest_entry(file="/etc/hostname"),
        1,
        "models entry file '/etc/hostname' is outside",
    ),
    # Named files are regular files under 1 MiB: /dev/zero would be read until memory ran out.
    Case(
        "config_dev_zero",
        _args("--config", "/dev/zero"),
        2,
        "config /dev/zero is not a regular file (a character device)",
    ),
    Case(
        "spec_file_dev_zero",
        _config('spec_file = "/dev/zero"\n'),
        2,
        "spec_file /dev/zero is not a regular file (a character device)",
    ),
    Case(
        "zenoh_config_dev_zero",
        _args("--zenoh-config", "/dev/zero"),
        2,
        "zenoh.config_file /dev/zero is not a regular file (a character device)",
    ),
    Case("config_fifo", config_fifo, 2, "fifo.toml is not a regular file (a FIFO)"),
    Case(
        "config_too_large",
        config_too_large,
        2,
        "big.toml is 2.1 MiB, more than the 1.0 MiB allowed",
    ),
    Case(
        "manifest_dev_zero",
        manifest_dev_zero,
        1,
        "manifest.json is not a regular file (a character device)",
    ),
]


@dataclass
class Attempt:
    case: Case
    ns: str
    rc: int
    stderr: str
    wall_s: float


@pytest.fixture(scope="module")
def attempts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[dict, list[str]]]:
    """Run every case (and the control) at once against one listening session."""
    if not (SHIPPED / MANIFEST_NAME).exists():
        pytest.skip("no shipped models")
    base = tmp_path_factory.mktemp("startup")
    good = base / "good"
    good.mkdir()
    for f in [*SHIPPED.glob("*.onnx"), SHIPPED / MANIFEST_NAME]:
        shutil.copy(f, good / f.name)
    port = free_loopback_port()
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert check_network_rule(conf) == []
    heard: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            heard.append(str(sample.key_expr))

    cases = [*CASES, Case("control", control, 0, "stopped (duration elapsed)")]
    with open_session(conf) as session:
        session.declare_subscriber("**", on_sample)
        # The launcher stops whatever is still running on the way out (a case that hangs).
        with Launcher(base / "logs") as launcher:
            procs = []
            for i, case in enumerate(cases):
                scratch = base / case.name
                scratch.mkdir()
                ns = f"s{i}_{port}"
                argv = [*case.setup(good, scratch), "--connect", f"tcp/127.0.0.1:{port}"]
                if case.name != "config_bad_namespace":
                    argv += ["--ns", ns]
                cmd = [sys.executable, "-m", "pew_runtime.cli.dispatch", "run", *argv]
                started = time.monotonic()
                proc = launcher.start(case.name, cmd, cwd=REPO, runs_to_end=True)
                procs.append((case, ns, proc, started))
            results = {}
            for case, ns, proc, started in procs:
                rc = proc.wait(120)
                # stdout and stderr together: stricter than stderr alone (nothing else printed).
                results[case.name] = Attempt(case, ns, rc, proc.output(),
                                             time.monotonic() - started)  # fmt: skip
        # A grace period for anything in flight from processes that have exited: no event
        # marks the arrival of what was never sent.
        time.sleep(0.5)
        with lock:
            yield results, list(heard)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_startup_fault_exits_nonzero_with_a_clear_message_and_publishes_nothing(
    attempts: tuple[dict, list[str]], case: Case
) -> None:
    results, heard = attempts
    got = results[case.name]
    assert got.rc == case.rc, got.stderr
    assert case.message in got.stderr, got.stderr
    lines = [line for line in got.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("pew-nav run: error:"), got.stderr
    assert "Traceback" not in got.stderr
    # Nothing at all from this attempt: not cmd_wheels, cmd_vel, subgoal, diagnostics...
    assert not [key for key in heard if key.startswith(got.ns + "/")], heard
    if case.name == "config_bad_namespace":
        assert not [key for key in heard if key.startswith("robot")]


def test_the_control_run_is_heard(attempts: tuple[dict, list[str]]) -> None:
    # Without this the "nothing published" checks above could pass with a deaf listener.
    results, heard = attempts
    control_run = results["control"]
    assert control_run.rc == 0, control_run.stderr
    assert f"{control_run.ns}/cmd_wheels" in heard
    # ...and only the control run was heard at all.
    assert all(key.startswith(control_run.ns + "/") for key in heard), set(heard)


def test_every_numeric_setting_has_a_checked_and_documented_range() -> None:
    # Issue 12, defect 5: a range for every int/float setting, enforced (config_limits) and
    # printed in docs/runtime.md's "Valid ranges" table.
    from pew_runtime.node.config import RuntimeConfig
    from pew_runtime.node.config_limits import limits

    cfg = RuntimeConfig()
    checked = {limit.key for limit in limits(cfg, DEFAULT_SPEC)}
    docs = (REPO / "docs" / "runtime.md").read_text()
    ranges = docs[docs.index("### Valid ranges") :]
    numeric = [
        f"{section}.{f.name}"
        for section, values in cfg.to_dict().items()
        if isinstance(values, dict)
        for f in dataclasses.fields(getattr(cfg, section))
        if "float" in str(f.type) or str(f.type) in ("int", "int | None")
    ]
    assert len(numeric) >= 15
    for key in numeric:
        assert key in checked, f"{key} has no range in pew_runtime/node/config_limits.py"
        assert f"`{key}`" in ranges, f"docs/runtime.md lists no range for {key}"

"""``pew-nav run``: load the model set, open zenoh, run the runtime until SIGINT or SIGTERM.

    pew-nav run --models models/ [--robot NAME|list] [--config FILE.toml] [--ns NS] [--sim-time]
                [--connect tcp/127.0.0.1:7447 ...] [--listen EP ...] [--zenoh-config FILE]
                [--zenoh-credentials FILE]
                [--cmd-vel twist|twist-stamped|off] [--no-cmd-wheels] [--record BAG]
                [--duration S] [--print-config]

The models are loaded and checked against the spec before any zenoh session opens, so a robot
given the wrong models publishes nothing at all and exits 1 with the reason. Command-line
options override the config file, and the config file a robot profile (``--robot``). On
SIGINT, SIGTERM, ``--duration`` or any failure the loops stop and a zero wheel command is the
last message sent before the session closes.

Exit status: 0 after a clean stop, 1 when the models are refused or the runtime failed,
2 for a bad command line or config.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from pew_runtime.cli.args import Parser, UsageError, guard
from pew_runtime.contract.dwa import DWAModel, ShieldedModel
from pew_runtime.contract.models import ModelError, load_model_set, read_manifest
from pew_runtime.contract.roles import LIDAR_ROLES, PEW_HRL_ROLES
from pew_runtime.contract.spec import Spec
from pew_runtime.node import robot_profiles
from pew_runtime.node.camera import CameraSetupError, require_pillow
from pew_runtime.node.config import ConfigError, RuntimeConfig, load_config
from pew_runtime.node.config_limits import check_limits
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.zenoh_checks import checked_zenoh_config
from pew_runtime.node.zenoh_runtime import zenoh_runtime
from pew_runtime.wire.bag import INPUT_ROLES, BagError, BagRecorder, stack_topics
from pew_runtime.wire.rmw_zenoh import TypeHashError
from pew_runtime.wire.transport import check_network_rule, open_session
from pew_runtime.wire.types import CompressedImage, Twist, TwistStamped

PROG = "pew-nav run"


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Run the onboard runtime (PEW -> HL -> LL over zenoh).")
    p.add_argument("--models", type=Path, help="model directory written by 'pew-nav export'")
    p.add_argument("--config", type=Path, help="runtime config (TOML); see docs/runtime.md")
    p.add_argument(
        "--robot",
        metavar="NAME",
        help="a shipped robot profile under --config (e.g. tb4-jazzy); 'list' lists them",
    )
    p.add_argument("--ns", help="namespace of the robot's keys (default: config, robot0)")
    p.add_argument("--sim-time", action="store_true", help="lockstep: time from the clock topic")
    p.add_argument(
        "--connect", action="append", metavar="EP", help="zenoh endpoint to connect to (repeat)"
    )
    p.add_argument(
        "--listen", action="append", metavar="EP", help="zenoh endpoint to listen on (repeat)"
    )
    p.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config; its values win")
    p.add_argument(
        "--zenoh-credentials",
        type=Path,
        metavar="FILE",
        help="this process's zenoh login, one line user:password (configs/zenoh-secure.json5)",
    )
    p.add_argument(
        "--cmd-vel",
        choices=("twist", "twist-stamped", "off"),
        help="body velocity on cmd_vel (default: config, off)",
    )
    p.add_argument(
        "--no-cmd-wheels",
        action="store_true",
        help="do not publish cmd_wheels (drive through cmd_vel alone)",
    )
    p.add_argument(
        "--record", type=Path, metavar="BAG", help="record every topic to a new rosbag2 (MCAP) bag"
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--print-config", action="store_true", help="print the resolved config as TOML and exit"
    )
    return p


def resolve_config(args: argparse.Namespace) -> RuntimeConfig:
    """The config file (or defaults) over the robot profile, if any, with the command line's
    overrides applied."""
    try:
        robot = getattr(args, "robot", None)
        base = robot_profiles.read(robot)[0] if robot else None
        cfg = load_config(args.config, base)
        zenoh_cfg = cfg.zenoh
        if args.connect:
            zenoh_cfg = dataclasses.replace(zenoh_cfg, connect=tuple(args.connect))
        if args.listen:
            zenoh_cfg = dataclasses.replace(zenoh_cfg, listen=tuple(args.listen))
        if args.zenoh_config:
            zenoh_cfg = dataclasses.replace(zenoh_cfg, config_file=str(args.zenoh_config))
        if getattr(args, "zenoh_credentials", None):
            zenoh_cfg = dataclasses.replace(zenoh_cfg, credentials_file=str(args.zenoh_credentials))
        changes: dict[str, Any] = {"zenoh": zenoh_cfg}
        if args.ns is not None:
            changes["namespace"] = args.ns
        if args.sim_time:
            changes["sim"] = dataclasses.replace(cfg.sim, enabled=True)
        nav: dict[str, Any] = {}
        if getattr(args, "cmd_vel", None) is not None:
            nav["cmd_vel"] = args.cmd_vel
        if getattr(args, "no_cmd_wheels", False):
            nav["cmd_wheels"] = False
        if nav:
            changes["navigation"] = dataclasses.replace(cfg.navigation, **nav)
        return dataclasses.replace(cfg, **changes)
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc


def run(args: argparse.Namespace) -> int:
    if getattr(args, "robot", None) == "list":
        for name in robot_profiles.names():
            print(f"{name}: {robot_profiles.read(name)[1].description}")
        return 0
    cfg = resolve_config(args)
    if args.print_config:
        print(cfg.to_toml(), end="")
        return 0
    dwa = cfg.navigation.controller == "dwa"
    if args.models is None and not dwa:
        raise UsageError("--models DIR is required (or navigation.controller = 'dwa')")
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration}")
    record = getattr(args, "record", None)
    if record is not None and (record.exists() or not record.parent.is_dir()):
        raise UsageError(f"--record {record}: must be a new directory in an existing one")
    cpus = set(cfg.loops.cpus)
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    for name, wanted in (("cpus", cpus), ("pew_cpus", set(cfg.loops.pew_cpus))):
        if wanted and not wanted <= allowed:
            raise UsageError(
                f"loops.{name} {sorted(wanted)}: this process may only run on CPUs "
                f"{sorted(allowed)}"
            )
    if cfg.sensors.camera and cfg.sensors.image_transport == "compressed":
        try:
            require_pillow()
        except CameraSetupError as exc:
            raise UsageError(str(exc)) from exc
    try:
        spec = cfg.spec()
        # every numeric setting in its range (docs/runtime.md, "Valid ranges")
        check_limits(cfg, spec)
        conf = checked_zenoh_config(cfg.zenoh)  # endpoints, config file: before any model
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc
    try:
        if dwa:  # the classical controller needs no model file (a --models DIR is ignored)
            models: dict[str, Any] = {"ll": DWAModel(spec, cfg.dwa)}
        else:
            roles, why = choose_hl(args.models, cfg.sensors.camera)
            models = load_model_set(
                args.models,
                spec,
                roles,
                threads=cfg.models.threads,
                dtype=cfg.models.dtype,
                spin=cfg.models.spin,
            )
            models = with_safety_layer(models, spec, cfg)
            # Said once the set is accepted: a refused set gets its one error line only.
            print(f"{PROG}: HL {roles[-2]} ({why})", file=sys.stderr, flush=True)
    except ModelError as exc:
        print(f"{PROG}: error: models refused, nothing started: {exc}", file=sys.stderr)
        return 1

    for problem in check_network_rule(conf):
        print(f"{PROG}: note: zenoh config leaves loopback: {problem}", file=sys.stderr)
    stop = threading.Event()
    reason = ["duration elapsed"]

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        reason[0] = signal.Signals(signum).name
        stop.set()

    files = ", ".join(f"{role}={m.path.name}" for role, m in models.items())
    robot = f"robot profile {args.robot}, " if getattr(args, "robot", None) else ""
    print(
        f"{PROG}: {robot}namespace {cfg.namespace!r}, models {files}, connect "
        f"{list(cfg.zenoh.connect)}, sim-time {'on' if cfg.sim.enabled else 'off'}",
        file=sys.stderr,
        flush=True,
    )
    # Restored on the way out, so an in-process caller (tests) gets its process back as it was.
    previous_interval = sys.getswitchinterval()
    previous_handlers: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous_handlers[signum] = signal.signal(signum, on_signal)
    # A shorter GIL switch interval bounds how long a Python-busy thread (a zenoh callback,
    # diagnostics) can hold up the LL thread once its scan has arrived.
    sys.setswitchinterval(cfg.loops.gil_switch_interval_s)
    # Every thread the process has now (some libraries start theirs at import), and before the
    # session opens: zenoh's and the runtime's threads, created later, inherit it.
    previous_cpus = _pin_threads(cpus) if cpus else {}
    try:
        distro = bag_ros_distro(cfg, getattr(args, "robot", None))
        status, snap = _serve(
            conf, models, spec, cfg, stop, reason, args.duration, record, ros_distro=distro
        )
    except zenoh.ZError as exc:  # e.g. a listen endpoint already taken
        print(f"{PROG}: error: zenoh session failed: {exc}", file=sys.stderr)
        return 1
    except TypeHashError as exc:  # zenoh.type_hash = "auto" and the robot did not say
        print(f"{PROG}: error: zenoh.type_hash auto: {exc}", file=sys.stderr)
        return 1
    except BagError as exc:  # --record could not even start its bag: nothing was published
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        sys.setswitchinterval(previous_interval)
        for tid, was in previous_cpus.items():
            with contextlib.suppress(OSError):  # that thread may have ended
                os.sched_setaffinity(tid, was)
        for signum, handler in previous_handlers.items():
            signal.signal(signum, handler)
    print(
        f"{PROG}: stopped ({reason[0]}); state {snap['navigation']['state']}, "
        f"{snap['counts']['commands']} commands, {snap['counts']['errors']} errors",
        file=sys.stderr,
    )
    return status


def _pin_threads(cpus: set[int]) -> dict[int, set[int]]:
    """Pin every thread of this process to ``cpus``; returns each one's previous CPUs."""
    previous = {}
    for task in Path("/proc/self/task").iterdir():
        tid = int(task.name)
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            previous[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cpus)
    return previous


def model_roles(directory: Path, camera: bool = True) -> tuple[str, ...]:
    """The roles to load (:func:`choose_hl`)."""
    return choose_hl(directory, camera)[0]


def choose_hl(directory: Path, camera: bool = True) -> tuple[tuple[str, ...], str]:
    """The roles to load and why: pew + hl + ll when the manifest lists an ``hl`` model and
    the robot has a camera (the paper's method; it wins when both are listed), else hl-lidar +
    ll (the lidar-only HL, no PEW). A robot without a camera (``sensors.camera = false``) and a
    model set without hl-lidar: :class:`ModelError`, before anything is loaded."""
    listed = {entry["role"] for entry in read_manifest(directory)["models"]}
    if not camera:
        if "hl-lidar" not in listed:
            raise ModelError(
                f"sensors.camera = false needs the lidar-only HL (role hl-lidar), and "
                f"{directory}/manifest.json lists {sorted(listed)}; export one "
                "(pew-nav export) or give the robot a camera"
            )
        return LIDAR_ROLES, "sensors.camera = false: no camera, so no PEW"
    if "hl" not in listed and "hl-lidar" in listed:
        return LIDAR_ROLES, "the model set has no PEW HL (role hl)"
    return PEW_HRL_ROLES, "the camera's PEW values and the lidar"


def with_safety_layer(models: dict[str, Any], spec: Spec, cfg: RuntimeConfig) -> dict[str, Any]:
    """``models`` with the LL wrapped in DWA's check when ``navigation.shield`` is on: what
    ``pew-nav run`` drives, and what ``pew-nav replay`` must rebuild to reproduce it."""
    if not cfg.navigation.shield or "ll" not in models:
        return models
    return {**models, "ll": ShieldedModel(models["ll"], spec, cfg.dwa)}


def _trained_with_shield(models: dict[str, Any], hl_role: str | None) -> bool:
    info = getattr(models.get(hl_role), "info", None) if hl_role else None
    return bool(info and info.training_config.get("shield", False))


def _serve(
    conf: zenoh.Config,
    models: dict[str, Any],
    spec: Spec,
    cfg: RuntimeConfig,
    stop: threading.Event,
    reason: list[str],
    duration: float | None,
    record: Path | None = None,
    ros_distro: str | None = None,
) -> tuple[int, dict[str, Any]]:
    """Run until ``stop``, ``duration`` or a dead loop; the final zero goes out on every path."""
    status = 0
    with open_session(conf) as session:
        # The recorder subscribes first, so it holds every message the runtime acts on, and
        # closes last, after the final zero command.
        recorder = None
        if record is not None:
            recorder = _recorder(session, record, cfg, spec, ros_distro)
        tap = recorder.write if recorder is not None else None
        runtime = zenoh_runtime(session, models, spec, cfg, tap=tap)
        if recorder is not None:
            recorder.on_failure = _recording_failed(runtime, record)
        if runtime.hl_role is not None:
            print(f"{PROG}: turn-back rule {runtime.turn_back_reason}", file=sys.stderr, flush=True)
        if isinstance(models.get("ll"), ShieldedModel):
            print(
                f"{PROG}: safety layer on (navigation.shield): the LL's commands pass DWA's "
                "check against the scan",
                file=sys.stderr,
                flush=True,
            )
        elif _trained_with_shield(models, runtime.hl_role):
            print(
                f"{PROG}: note: the HL was trained over the LL with the safety layer, and "
                "navigation.shield = false runs it without",
                file=sys.stderr,
                flush=True,
            )
        try:
            runtime.start()
            end = math.inf if duration is None else time.monotonic() + duration
            while not stop.wait(min(0.2, max(0.0, end - time.monotonic()))):
                if not runtime.alive:
                    reason[0], status = "a loop thread died", 1
                    break
                if time.monotonic() >= end:
                    break
        except BaseException as exc:  # KeyboardInterrupt before the handlers, anything else
            reason[0], status = f"{type(exc).__name__}: {exc}", 1
        finally:
            runtime.stop()  # the final zero command goes out before the session closes
            if recorder is not None:
                time.sleep(0.05)  # the final zero's local delivery to the recorder
                recorder.close()
    return status, runtime.snapshot()


def _recording_failed(runtime: Runtime, path: Path) -> Callable[[BaseException], None]:
    """What a failed ``--record`` does: one error in diagnostics (``errors``, ``last_error``)
    and one line on stderr; the runtime's control goes on without its recording."""

    def on_failure(exc: BaseException) -> None:
        runtime.faults.fault("recording", exc, stop_robot=False)
        print(
            f"{PROG}: error: recording to {path} stopped ({type(exc).__name__}: {exc}); "
            "the runtime goes on without it",
            file=sys.stderr,
            flush=True,
        )

    return on_failure


def bag_ros_distro(cfg: RuntimeConfig, robot: str | None) -> str | None:
    """The ROS 2 distro a ``--record`` bag names in metadata.yaml: the robot profile's, else
    what the rmw_zenoh layout's type hashes imply (RIHS01: "jazzy", the LTS that has them;
    none: "humble"); None (rosbags' ``rosbags``) where nothing says (the bridge layout without
    a profile, ``zenoh.type_hash = "auto"``)."""
    if robot:
        distro = robot_profiles.read(robot)[1].distro
        if distro:
            return distro
    if cfg.zenoh.key_layout == "rmw_zenoh":
        return {"rihs01": "jazzy", "none": "humble"}.get(cfg.zenoh.type_hash)
    return None


def _recorder(
    session: zenoh.Session, path: Path, cfg: RuntimeConfig, spec: Spec, ros_distro: str | None
) -> BagRecorder:
    cmd_vel = {"twist": Twist.ROS_TYPE, "twist-stamped": TwistStamped.ROS_TYPE}
    topics = stack_topics(cfg.keys(), cmd_vel.get(cfg.navigation.cmd_vel))
    if cfg.sensors.image_transport == "compressed":  # the image topic carries JPEG/PNG
        topics = [
            dataclasses.replace(t, ros_type=CompressedImage.ROS_TYPE) if t.role == "image" else t
            for t in topics
        ]
    extra = {"recorded_by": PROG, "runtime_config": cfg.to_dict(), "spec": spec.to_json()}
    return BagRecorder(session, path, topics, extra, tapped=INPUT_ROLES, ros_distro=ros_distro)


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())

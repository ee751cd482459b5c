"""``pew-nav doctor``: listen to a live robot for a bounded time and check what the runtime
needs of it, as the config (and robot profile) says it should be.

    pew-nav doctor [--robot NAME] [--config FILE.toml] [--connect EP ...] [--ns NS]
                   [--listen-s S] [--sim-time] [--write FILE]

Per expected topic: whether it is seen, its rate, its message type (decoded as the config's
type) and, with ``zenoh.key_layout = "rmw_zenoh"``, the type hash in its key against what the
config publishes with (``zenoh.type_hash``); its frame_ids against the profile's. Then whether
``tf_static`` gives the lidar's mount (``base_link -> <scan frame>``, compared with the
profile's), the clock source (a ``clock`` topic means sim time), and with rmw_zenoh which
``cmd_vel`` type the base subscribes. One ``PASS``/``FAIL``/``NOTE`` line per check.

Then, from everything it heard in the layout (not only the configured keys:
``pew_runtime.node.doctor_config``), the runtime config that would work for that robot, printed
as TOML (and saved with ``--write FILE``, never over an existing file), or one ``MISSING`` line
per piece it could not find. Exit 1 when a required check fails (the robot would not drive, or
would drive wrongly, with the config given) or a piece is missing, 0 otherwise, 2 for a bad
command line or config. It publishes nothing and declares no liveliness token.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext as zenoh_ext

from pew_runtime.cli.args import Parser, UsageError, guard
from pew_runtime.node import robot_profiles
from pew_runtime.node.config import ConfigError, RuntimeConfig
from pew_runtime.node.doctor_config import Discovery, Proposal, propose
from pew_runtime.node.run_cli import resolve_config
from pew_runtime.node.tf_buffer import TfBuffer
from pew_runtime.node.zenoh_checks import checked_zenoh_config
from pew_runtime.node.zenoh_runtime import LATE_JOINER_HISTORY
from pew_runtime.wire.codec import decode
from pew_runtime.wire.rmw_zenoh import (
    NO_TYPE_HASH,
    TypeHashError,
    data_key,
    dds_type_name,
    robot_type_hashes,
    type_hash,
)
from pew_runtime.wire.transport import open_session
from pew_runtime.wire.types import (
    Clock,
    CompressedImage,
    DecodeError,
    Image,
    Odometry,
    Scan,
    TFMessage,
    Twist,
    TwistStamped,
)

PROG = "pew-nav doctor"
MAX_FRAMES = 8  # distinct frame_ids kept per topic: the wire decides how many there are


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Check a live robot against a robot profile / config.")
    p.add_argument("--robot", metavar="NAME", help="a shipped robot profile (pew-nav run --robot)")
    p.add_argument("--config", type=Path, help="runtime config (TOML), over the profile")
    p.add_argument("--ns", help="namespace of the robot's keys (default: config)")
    p.add_argument("--connect", action="append", metavar="EP", help="zenoh endpoint (repeat)")
    p.add_argument("--listen", action="append", metavar="EP", help="zenoh listen endpoint")
    p.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config; its values win")
    p.add_argument("--sim-time", action="store_true", help="expect a clock topic (lockstep)")
    p.add_argument("--listen-s", type=float, default=3.0, help="how long to listen (s)")
    p.add_argument(
        "--write", type=Path, metavar="FILE", help="save the runtime config built (a new file)"
    )
    return p


@dataclass
class Seen:
    """What arrived on one topic."""

    ros_type: str
    kind: type
    arrivals: list[float] = field(default_factory=list)
    undecodable: int = 0
    last_error: str = ""
    frames: set[str] = field(default_factory=set)
    child_frames: set[str] = field(default_factory=set)
    hashes: set[str] = field(default_factory=set)  # rmw_zenoh: the keys' type-hash chunks
    lock: threading.Lock = field(default_factory=threading.Lock)

    def offer(self, key: str, payload: bytes, now: float) -> None:
        try:
            msg = decode(self.kind, payload)
        except DecodeError as exc:
            with self.lock:
                self.undecodable += 1
                self.last_error = str(exc)[:200]
            return
        with self.lock:
            self.arrivals.append(now)
            if len(self.hashes) < MAX_FRAMES and key.count("/") >= 2:
                self.hashes.add(key.rsplit("/", 1)[1])
            for attr, into in (("frame_id", self.frames), ("child_frame_id", self.child_frames)):
                value = getattr(msg, attr, None)
                if isinstance(value, str) and len(into) < MAX_FRAMES:
                    into.add(value)

    def rate_hz(self) -> float:
        a = self.arrivals
        return (len(a) - 1) / (a[-1] - a[0]) if len(a) > 1 and a[-1] > a[0] else math.nan


class Report:
    def __init__(self) -> None:
        self.failed = 0

    def line(self, verdict: str, what: str, detail: str) -> None:
        self.failed += verdict == "FAIL"
        print(f"{verdict:<4} {what}: {detail}", flush=True)


def expected_topics(cfg: RuntimeConfig) -> dict[str, tuple[type, bool]]:
    """role -> (message type, required) for what the runtime reads."""
    topics: dict[str, tuple[type, bool]] = {"scan": (Scan, True), "odom": (Odometry, True)}
    if cfg.sensors.camera:
        image = CompressedImage if cfg.sensors.image_transport == "compressed" else Image
        topics["image"] = (image, True)
    topics["clock"] = (Clock, cfg.sim.enabled)
    if cfg.tf.enabled:
        topics["tf"] = (TFMessage, False)
    return topics


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.listen_s) and 0 < args.listen_s <= 60):
        raise UsageError(f"--listen-s must be in (0, 60] s, got {args.listen_s}")
    if args.write is not None and (args.write.exists() or not args.write.parent.is_dir()):
        raise UsageError(f"--write {args.write}: must be a new file in an existing directory")
    args.cmd_vel, args.no_cmd_wheels = None, False  # what resolve_config reads of run's options
    cfg = resolve_config(args)
    expected = robot_profiles.read(args.robot)[1] if args.robot else None
    try:
        conf = checked_zenoh_config(cfg.zenoh)
    except ConfigError as exc:
        raise UsageError(str(exc)) from exc
    rmw = cfg.zenoh.key_layout == "rmw_zenoh"
    k = cfg.keys()
    topics = expected_topics(cfg)
    seen = {role: Seen(kind.ROS_TYPE, kind) for role, (kind, _) in topics.items()}
    found = Discovery(rmw, cfg.zenoh.domain_id)
    statics: dict[str, TfBuffer] = {}  # tf_static topic -> its transforms
    print(
        f"{PROG}: {'robot profile ' + args.robot + ', ' if args.robot else ''}namespace "
        f"{cfg.namespace!r}, layout {cfg.zenoh.key_layout}, connect {list(cfg.zenoh.connect)}, "
        f"listening {args.listen_s:g} s",
        flush=True,
    )
    t0 = time.monotonic()

    def key_of(role: str, ros_type: str) -> str:
        topic = getattr(k, role)
        return data_key(cfg.zenoh.domain_id, "/" + topic, ros_type, any_hash=True) if rmw else topic

    tokens: list[str] = []
    with open_session(conf) as session:
        own = str(session.zid())
        subs: list[Any] = []
        for role, s in seen.items():

            def on_sample(sample: zenoh.Sample, s: Seen = s) -> None:
                s.offer(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic() - t0)

            subs.append(session.declare_subscriber(key_of(role, s.ros_type), on_sample))
        wide = f"{cfg.zenoh.domain_id}/**" if rmw else "**"

        def on_any(sample: zenoh.Sample) -> None:
            found.offer(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic() - t0)

        subs.append(session.declare_subscriber(wide, on_any))
        static_count = [0]
        lock = threading.Lock()

        def on_static(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            topic = key.split("/", 1)[1].rsplit("/", 2)[0] if rmw else key
            with lock:
                static_count[0] += 1
                if topic not in statics and len(statics) < MAX_FRAMES:
                    statics[topic] = TfBuffer(cfg.tf.buffer_s)
                buffer = statics.get(topic)
            if buffer is not None:
                buffer.offer_bytes(sample.payload.to_bytes(), True)

        if cfg.tf.enabled:
            # Every tf_static under the layout, not only the configured one, so a robot whose
            # tf_static lies elsewhere (not namespaced) is found; asked for history, so the
            # publisher's cache of what was sent before the doctor started is heard.
            static_key = (
                f"{cfg.zenoh.domain_id}/**/tf_static/{dds_type_name(TFMessage.ROS_TYPE)}/*"
                if rmw
                else "**/tf_static"
            )
            subs.append(
                zenoh_ext.declare_advanced_subscriber(
                    session, static_key, on_static, history=LATE_JOINER_HISTORY
                )
            )
        if rmw:
            replies = session.liveliness().get(f"@ros2_lv/{cfg.zenoh.domain_id}/**")
            for reply in replies:
                if reply.ok is not None:
                    tokens.append(str(reply.ok.key_expr))
        time.sleep(max(0.0, args.listen_s - (time.monotonic() - t0)))
        for sub in subs:
            sub.undeclare()
    with lock:
        statics = dict(statics)
    tf = statics.get(k.tf_static) or TfBuffer(cfg.tf.buffer_s)
    status = _report(cfg, expected, topics, seen, tf, static_count[0], tokens, rmw, own)
    proposal = propose(cfg, expected, found, statics, tokens, own)
    return _print_proposal(proposal, args.write) or status


def _print_proposal(proposal: Proposal, write: Path | None) -> int:
    """Print the runtime config built (and save it with ``--write``), or each missing piece;
    1 when pieces are missing, else 0."""
    for note in proposal.notes:
        print(f"NOTE {note}", flush=True)
    if proposal.toml is None:
        for piece in proposal.missing:
            print(f"MISSING {piece}", flush=True)
        print(
            f"{PROG}: no working runtime config: {len(proposal.missing)} missing piece(s)"
            + (f"; {write} not written" if write is not None else ""),
            flush=True,
        )
        return 1
    print(f"{PROG}: a runtime config that works for the robot heard:", flush=True)
    print(proposal.toml, end="", flush=True)
    if write is not None:
        try:
            with write.open("x", encoding="utf-8") as f:  # "x": never over an existing file
                f.write(proposal.toml)
        except OSError as exc:
            raise UsageError(f"--write {write}: {exc.strerror or exc}") from exc
        print(f"{PROG}: wrote {write} (pew-nav run --config {write})", flush=True)
    return 0


def _report(
    cfg: RuntimeConfig,
    expected: robot_profiles.Expected | None,
    topics: dict[str, tuple[type, bool]],
    seen: dict[str, Seen],
    tf: TfBuffer,
    statics: int,
    tokens: list[str],
    rmw: bool,
    own: str,
) -> int:
    report = Report()
    k = cfg.keys()
    want_hash = cfg.zenoh.type_hash
    for role, (kind, required) in topics.items():
        s, topic = seen[role], "/" + getattr(k, role)
        what = f"{role} ({topic}, {kind.ROS_TYPE})"
        if not s.arrivals:
            if s.undecodable:
                why = f"{s.undecodable} messages that are not {kind.ROS_TYPE}: {s.last_error}"
            else:
                why = "not seen"
            if role == "clock" and not required:
                report.line("NOTE", what, "not seen: wall-clock time (sim.enabled = false)")
            else:
                report.line("FAIL" if required else "NOTE", what, why)
            continue
        parts = [f"{len(s.arrivals)} messages, {s.rate_hz():.1f} Hz"]
        verdict = "PASS"
        if s.undecodable:
            parts.append(f"{s.undecodable} undecodable ({s.last_error})")
            verdict = "FAIL"
        if rmw:
            parts.append(f"type hash {', '.join(sorted(s.hashes))}")
            wrong = _hash_problem(kind.ROS_TYPE, s.hashes, want_hash)
            if wrong:
                parts.append(wrong)
                verdict = "FAIL"
        frames = ", ".join(sorted(s.frames)) or "-"
        parts.append(f"frame_id {frames}")
        want_frame = {"scan": "scan_frame", "image": "camera_frame"}.get(role)
        if expected is not None and want_frame and getattr(expected, want_frame):
            if s.frames != {getattr(expected, want_frame)}:
                parts.append(f"the profile expects {getattr(expected, want_frame)!r}")
                verdict = "FAIL"
        if role == "odom":
            children = ", ".join(sorted(s.child_frames)) or "-"
            parts.append(f"child_frame_id {children}")
            want = expected.odom_child_frame if expected is not None else ""
            if want and s.child_frames != {want}:
                parts.append(f"the profile expects {want!r}")
                verdict = "FAIL"
        if role == "clock":
            parts.append(
                "sim time (sim.enabled = true)"
                if cfg.sim.enabled
                else "a clock is published but sim.enabled = false: the runtime runs on wall time"
            )
        report.line(verdict, what, "; ".join(parts))
    _check_mount(report, cfg, expected, seen["scan"], tf, statics)
    if rmw:
        _check_cmd_vel(report, cfg, tokens, own)
    else:
        report.line("NOTE", "cmd_vel", "the subscriber's type is not visible through the bridge")
    if report.failed:
        print(f"{PROG}: {report.failed} check(s) failed", flush=True)
        return 1
    print(f"{PROG}: every required check passed", flush=True)
    return 0


def _hash_problem(ros_type: str, chunks: set[str], mode: str) -> str:
    if not chunks:
        return ""
    if mode == "auto":
        kinds = {c == NO_TYPE_HASH for c in chunks}
        return "" if len(kinds) == 1 else "published both with and without a type hash"
    want = type_hash(ros_type, mode)
    wrong = sorted(c for c in chunks if c != want)
    if not wrong:
        return ""
    hint = "none" if wrong[0] == NO_TYPE_HASH else "rihs01"
    return f"zenoh.type_hash = {mode!r} expects {want}: set zenoh.type_hash = {hint!r}"


def _check_mount(
    report: Report,
    cfg: RuntimeConfig,
    expected: robot_profiles.Expected | None,
    scan: Seen,
    tf: TfBuffer,
    statics: int,
) -> None:
    base = cfg.tf.base_frame
    frames = sorted(f for f in scan.frames if f.lstrip("/") != base.lstrip("/"))
    what = f"lidar mount ({base} -> scan frame)"
    if not scan.frames:
        report.line("FAIL", what, "no scan, so no frame to look up")
        return
    if not frames:
        report.line("PASS", what, f"the scan is in {base} itself: no mount needed")
        return
    if cfg.sensors.mount == "config" or not cfg.tf.enabled:
        s = cfg.sensors
        report.line(
            "NOTE", what, f"from the config: ({s.lidar_x:g}, {s.lidar_y:g}, yaw {s.lidar_yaw:g})"
        )
        return
    for frame in frames:
        pose = tf.static_pose(base, frame)
        if pose is None:
            report.line(
                "FAIL",
                what,
                f"no tf_static {base} -> {frame!r} ({statics} tf_static messages heard): the "
                "runtime would refuse every scan; run robot_state_publisher or set "
                "sensors.mount = 'config' and sensors.lidar_x/y/yaw",
            )
            continue
        detail = f"{frame}: ({pose.x:.3f}, {pose.y:.3f}, yaw {pose.yaw:.3f}) from tf_static"
        verdict = "PASS"
        if expected is not None and expected.lidar_mount is not None:
            x, y, yaw = expected.lidar_mount
            d_yaw = math.remainder(pose.yaw - yaw, 2 * math.pi)
            if math.hypot(pose.x - x, pose.y - y) > 0.01 or abs(d_yaw) > 0.02:
                detail += f"; the profile says ({x:.3f}, {y:.3f}, yaw {yaw:.3f})"
                verdict = "FAIL"
        report.line(verdict, what, detail)


def _check_cmd_vel(report: Report, cfg: RuntimeConfig, tokens: list[str], own: str) -> None:
    topic = "/" + cfg.keys().cmd_vel
    mangled = topic.replace("/", "%")
    subs = [t for t in tokens if "/MS/" in t and f"/{mangled}/" in t and own not in t]
    what = f"cmd_vel ({topic})"
    if not subs:
        report.line("NOTE", what, "no subscription token seen (is the base driver up?)")
        return
    types = {t.split("/")[-3] for t in subs}
    ours = {"twist": Twist, "twist-stamped": TwistStamped}.get(cfg.navigation.cmd_vel)
    want = ours.ROS_TYPE.replace("/msg/", "::msg::dds_::") + "_" if ours else ""
    detail = f"the base subscribes {', '.join(sorted(types))}"
    try:
        detail += f"; its graph uses type hashes {robot_type_hashes(tokens, own)!r}"
    except TypeHashError as exc:
        detail += f"; {exc}"
    if ours is None:
        report.line("NOTE", what, detail + "; navigation.cmd_vel = 'off'")
    elif want in types:
        report.line("PASS", what, detail)
    else:
        report.line("FAIL", what, detail + f"; navigation.cmd_vel = {cfg.navigation.cmd_vel!r}")


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())

"""A robot and an attacker of our own, outside the runtime: none of the project's code.

This module imports no ``pew_runtime``, ``sim_bridge`` or other project module (a test holds
it to that): messages are ROS 2 CDR made and read with the ``rosbags`` typestore, sent and heard
with raw ``zenoh``, the sensor layout and the wheel limit are the spec's numbers written out
here, and ``pew-nav run`` is a child process. What it sees of the runtime is what a robot sees:
``cmd_wheels`` and ``diagnostics``.

The robot (one zenoh peer, listening on a loopback port the runtime connects to) publishes a
lidar in frame ``laser`` at 10 Hz (walls 3 m away all round), its mount on ``tf_static``
(``base_link -> laser``, at the centre) once a second, odometry at 50 Hz (standing at the
origin), images at 5 Hz, and goals 50 m ahead; every sample carries an rmw_zenoh attachment with
the robot's GID. The attacker is a second peer on the same loopback network with a GID of its
own. :func:`run_soak` runs every attack of :data:`ATTACKS` in turn, round after round, against
one live runtime, with healthy stretches between them, and reports what it saw: the command
rate and gaps, every command's value, the runtime's VmRSS over time, its stderr log's size,
each diagnostics message's size, and for each attack the verdict the runtime's counters must
show (checked by the attack from what it sent, not from the runtime's code).

    python tests/outside_robot.py --seconds 60 --json f.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

REPO = Path(__file__).resolve().parent.parent
TS = get_typestore(Stores.ROS2_HUMBLE)
SCAN_T, ODOM_T, IMAGE_T = (
    "sensor_msgs/msg/LaserScan",
    "nav_msgs/msg/Odometry",
    "sensor_msgs/msg/Image",
)
GOAL_T, TF_T = "geometry_msgs/msg/PoseStamped", "tf2_msgs/msg/TFMessage"
JOINTS_T, DIAG_T = "sensor_msgs/msg/JointState", "diagnostic_msgs/msg/DiagnosticArray"

# The robot the shipped models were made for (the spec, written out: no project code here).
BEAMS, ANGLE_MIN, RANGE_MIN, RANGE_MAX = 360, -math.pi, 0.05, 5.6
ANGLE_INC = 2 * math.pi / BEAMS
CAMERA = (128, 128)  # height, width
MAX_WHEEL_SPEED = 14.3  # rad/s
LL_HZ = 10.0

ROBOT_GID = bytes(range(16))
ATTACKER_GID = bytes(range(100, 116))


# ----------------------------------------------------------------------------------------------
# Messages: rosbags objects, CDR bytes
# ----------------------------------------------------------------------------------------------


def _m(name: str) -> Any:
    return TS.types[name]


def _header(stamp: float, frame: str) -> Any:
    sec, nsec = divmod(round(stamp * 1e9), 10**9)
    return _m("std_msgs/msg/Header")(
        stamp=_m("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec), frame_id=frame
    )


def cdr(msg: Any) -> bytes:
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__, little_endian=True))


def restamp(payload: bytes, stamp: float) -> bytes:
    """A header-first message with its stamp replaced (bytes 4-12: after the CDR header)."""
    return payload[:4] + struct.pack("<iI", *divmod(round(stamp * 1e9), 10**9)) + payload[12:]


def scan(
    stamp: float,
    ranges: np.ndarray,
    frame: str = "laser",
    angle_min: float = ANGLE_MIN,
    angle_increment: float = ANGLE_INC,
    range_max: float = RANGE_MAX,
) -> bytes:
    ranges = np.asarray(ranges, np.float32)
    return cdr(
        _m(SCAN_T)(
            header=_header(stamp, frame),
            angle_min=angle_min,
            angle_max=angle_min + (len(ranges) - 1) * angle_increment,
            angle_increment=angle_increment,
            time_increment=0.0,
            scan_time=1.0 / LL_HZ,
            range_min=RANGE_MIN,
            range_max=range_max,
            ranges=ranges,
            intensities=np.zeros(0, np.float32),
        )
    )


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return _m("geometry_msgs/msg/Vector3")(x=x, y=y, z=z)


def _quat(yaw: float) -> Any:
    return _m("geometry_msgs/msg/Quaternion")(
        x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
    )


def odometry(stamp: float, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> bytes:
    pose = _m("geometry_msgs/msg/Pose")(
        position=_m("geometry_msgs/msg/Point")(x=x, y=y, z=0.0), orientation=_quat(yaw)
    )
    twist = _m("geometry_msgs/msg/Twist")(linear=_vec(), angular=_vec())
    return cdr(
        _m(ODOM_T)(
            header=_header(stamp, "odom"),
            child_frame_id="base_link",
            pose=_m("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=np.zeros(36)),
            twist=_m("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)),
        )
    )


def image(stamp: float) -> bytes:
    h, w = CAMERA
    return cdr(
        _m(IMAGE_T)(
            header=_header(stamp, "camera"), height=h, width=w, encoding="rgb8", is_bigendian=0,
            step=3 * w, data=np.full(h * w * 3, 90, np.uint8),
        )
    )  # fmt: skip


def goal(stamp: float, x: float, y: float, frame: str = "odom") -> bytes:
    pose = _m("geometry_msgs/msg/Pose")(
        position=_m("geometry_msgs/msg/Point")(x=x, y=y, z=0.0), orientation=_quat(0.0)
    )
    return cdr(_m(GOAL_T)(header=_header(stamp, frame), pose=pose))


def tf_message(transforms: list[tuple[float, str, str, float]]) -> bytes:
    """``(stamp, parent, child, yaw)`` each, at the parent's origin."""
    return cdr(
        _m(TF_T)(
            transforms=[
                _m("geometry_msgs/msg/TransformStamped")(
                    header=_header(stamp, parent),
                    child_frame_id=child,
                    transform=_m("geometry_msgs/msg/Transform")(
                        translation=_vec(), rotation=_quat(yaw)
                    ),
                )
                for stamp, parent, child, yaw in transforms
            ]
        )
    )


def wheels(payload: bytes) -> tuple[float, float, float]:
    """(stamp, left, right) of a ``cmd_wheels`` JointState (NaN for a wheel it does not name)."""
    msg = TS.deserialize_cdr(payload, JOINTS_T)
    speed = dict(zip(msg.name, (float(v) for v in msg.velocity), strict=False))
    left = next((v for n, v in speed.items() if "left" in n), math.nan)
    right = next((v for n, v in speed.items() if "right" in n), math.nan)
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, left, right


def diagnostics(payload: bytes) -> dict[str, tuple[int, str, dict[str, str]]]:
    """status name -> (level, message, values) of a DiagnosticArray."""
    msg = TS.deserialize_cdr(payload, DIAG_T)
    return {
        s.name: (int(s.level), s.message, {kv.key: kv.value for kv in s.values}) for s in msg.status
    }


JUNK = b"\x00\x01\x00\x00junk"
ROOM = np.full(BEAMS, 3.0, np.float32)
FREE = np.full(BEAMS, RANGE_MAX, np.float32)
WALL = np.full(BEAMS, 0.1, np.float32)  # inside the contact distance all round


# ----------------------------------------------------------------------------------------------
# zenoh: loopback only, no multicast
# ----------------------------------------------------------------------------------------------


def loopback_config(listen: list[str], connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("listen/endpoints", listen),
                       ("connect/endpoints", connect), ("scouting/multicast/enabled", False),
                       ("scouting/gossip/enabled", True)):  # fmt: skip
        conf.insert_json5(key, json.dumps(value))
    return conf


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Peer:
    """One zenoh session publishing with an rmw_zenoh attachment (sequence number, source
    time, GID) on every sample, so the runtime tells this publisher from others."""

    KEYS: ClassVar[dict[str, str]] = {
        "scan": "scan", "odom": "odom", "image": "camera/image_raw", "goal": "goal_pose",
        "tf": "tf", "tf_static": "tf_static", "cmd_wheels": "cmd_wheels",
        "diagnostics": "diagnostics",
    }  # fmt: skip

    def __init__(self, conf: zenoh.Config, ns: str, gid: bytes) -> None:
        self.session = zenoh.open(conf)
        self.ns, self.gid = ns, gid
        self._seq = 0
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self.sent: dict[str, int] = {}

    def key(self, topic: str) -> str:
        return f"{self.ns}/{self.KEYS[topic]}"

    def put(self, topic: str, payload: bytes) -> None:
        with self._lock:
            self._seq += 1
            attachment = struct.pack("<qqB16s", self._seq, time.time_ns(), 16, self.gid)
            pub = self._pubs.get(topic)
            if pub is None:  # blocking: every sample is delivered, so counts can be exact
                pub = self._pubs[topic] = self.session.declare_publisher(
                    self.key(topic), congestion_control=zenoh.CongestionControl.BLOCK
                )
            self.sent[topic] = self.sent.get(topic, 0) + 1
        pub.put(payload, attachment=attachment)

    def close(self) -> None:
        self.session.close()


# ----------------------------------------------------------------------------------------------
# The robot
# ----------------------------------------------------------------------------------------------


class Robot:
    """The robot's own streams on ``peer``, and what comes back from the runtime."""

    def __init__(self, peer: Peer) -> None:
        self.peer = peer
        self.t0 = time.monotonic()
        self.ranges = ROOM  # what the robot's own lidar sees
        self.odom_paused = False
        self.odom_epoch = self.t0  # odometry stamps are monotonic - epoch (a restart moves it)
        self._scan = scan(0.0, ROOM)
        self._odom, self._image = odometry(0.0), image(0.0)
        self._mount = tf_message([(0.0, "base_link", "laser", 0.0)])
        self.scans_sent = 0
        self.lock = threading.Lock()
        self.cmds: list[tuple[float, float, float]] = []  # (arrival, left, right)
        self.diags: list[tuple[float, int, dict[str, tuple[int, str, dict[str, str]]]]] = []
        self.bad_replies = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        s = peer.session
        self._subs = [s.declare_subscriber(peer.key("cmd_wheels"), self._on_cmd),
                      s.declare_subscriber(peer.key("diagnostics"), self._on_diag)]  # fmt: skip

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            _, left, right = wheels(sample.payload.to_bytes())
        except Exception:  # the runtime's output is data here too
            with self.lock:
                self.bad_replies += 1
            return
        with self.lock:
            self.cmds.append((now, left, right))

    def _on_diag(self, sample: zenoh.Sample) -> None:
        now, payload = time.monotonic(), sample.payload.to_bytes()
        try:
            parsed = diagnostics(payload)
        except Exception:
            with self.lock:
                self.bad_replies += 1
            return
        with self.lock:
            self.diags.append((now, len(payload), parsed))

    def _run(self) -> None:
        k, dt = 0, 0.02
        while not self._stop.wait(max(0.0, self.t0 + k * dt - time.monotonic())):
            now = time.monotonic()
            t = round(now - self.t0, 6)
            if not self.odom_paused:
                self.peer.put("odom", restamp(self._odom, round(now - self.odom_epoch, 6)))
            if k % 5 == 0:
                payload = self._scan if self.ranges is ROOM else scan(0.0, self.ranges)
                self.peer.put("scan", restamp(payload, t))
                self.scans_sent += 1
            if k % 10 == 0:
                self.peer.put("image", restamp(self._image, t))
            if k % 50 == 0:
                self.peer.put("tf_static", self._mount)
            k += 1

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 6)

    def goal(self, x: float, y: float = 0.0, frame: str = "odom") -> None:
        """A goal stamped now, sent three times (as a bridge repeats it) 30 ms apart."""
        payload = goal(time.time(), x, y, frame)
        for _ in range(3):
            self.peer.put("goal", payload)
            time.sleep(0.03)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2)

    def commands(self, start: float = -math.inf, end: float = math.inf) -> list[tuple[float, ...]]:
        with self.lock:
            return [c for c in self.cmds if start <= c[0] < end]

    def diag_before(self, t: float) -> dict[str, Any]:
        """The last diagnostics message heard before ``t`` (``_flat``, with ``_t``: when)."""
        with self.lock:
            got = [d for d in self.diags if d[0] < t]
        return {**_flat(got[-1][2]), "_t": got[-1][0]} if got else {}

    def diag_after(self, t: float, timeout: float = 3.0) -> dict[str, Any]:
        """The first diagnostics message heard at or after ``t`` (waits for it)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                got = [d for d in self.diags if d[0] >= t]
            if got:
                return {**_flat(got[0][2]), "_t": got[0][0]}
            time.sleep(0.02)
        raise AssertionError(f"no diagnostics after t = {t - self.t0:.1f} s")


def _flat(parsed: dict[str, tuple[int, str, dict[str, str]]]) -> dict[str, Any]:
    """{'inputs': values, 'inputs_level': level, 'inputs_message': message, 'navigation': ...}"""
    out: dict[str, Any] = {}
    for name, (level, message, values) in parsed.items():
        short = name.split(": ", 1)[-1]
        out[short], out[short + "_level"], out[short + "_message"] = values, level, message
    return out


# ----------------------------------------------------------------------------------------------
# Attacks: what is sent, and the verdict the runtime's counters must show
# ----------------------------------------------------------------------------------------------


def periodic(rate_hz: float, until: float, send: Callable[[int], None]) -> threading.Thread:
    """``send(i)`` at ``rate_hz`` until ``until`` (monotonic), in a thread of its own."""

    def run() -> None:
        i, t0 = 0, time.monotonic()
        while (nxt := t0 + i / rate_hz) < until:
            time.sleep(max(0.0, nxt - time.monotonic()))
            send(i)
            i += 1

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


@dataclasses.dataclass
class Attack:
    """One attack: ``run(ctx, start, end)`` sends it; ``verdict(before, after, sent, ctx)`` lists
    what is wrong with the runtime's counters (diagnostics before and after the window) given
    what the attacker sent. ``stop``: the robot must stand still from ``stop_after_s`` into the
    window (its gaps and rate are not bounded there); otherwise it must keep driving at its
    rate."""

    name: str
    run: Callable[[Ctx, float, float], None]
    verdict: Callable[[dict[str, Any], dict[str, Any], dict[str, Any], Ctx], list[str]]
    stop: bool = False
    stop_after_s: float = 0.0
    seconds: float = 4.0


@dataclasses.dataclass
class Ctx:
    """What an attack acts through; ``round`` varies its names and layouts between rounds."""

    robot: Robot
    attacker: Peer
    round: int = 0


def delta(before: dict[str, Any], after: dict[str, Any], key: str) -> int:
    return int(after["inputs"].get(key, 0)) - int(before.get("inputs", {}).get(key, 0))


def expect(problems: list[str], ok: bool, what: str) -> None:
    if not ok:
        problems.append(what)


def _hour_ahead(ctx: Ctx, start: float, end: float) -> None:
    """Free-space scans stamped one hour ahead from the attacker at 2.5 Hz; the robot's own
    lidar sees a wall (contact) from 1 s in."""
    a = ctx.attacker
    thread = periodic(2.5, end, lambda i: a.put("scan", scan(ctx.robot.now() + 3600.0, FREE)))
    time.sleep(max(0.0, start + 1.0 - time.monotonic()))
    ctx.robot.ranges = WALL
    thread.join()
    time.sleep(max(0.0, end - time.monotonic()))
    ctx.robot.ranges = ROOM


def _hour_ahead_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    off = delta(b, a, "scan_off_time_line")
    expect(p, off == sent["scan"], f"scan_off_time_line +{off}, sent {sent['scan']}")
    expect(p, delta(b, a, "scan_out_of_order") == 0, "the robot's own scans refused")
    nav = a["navigation_message"]
    expect(p, nav.startswith("failed") and "contact" in nav, f"navigation {nav!r}")
    return p


def _ahead_within(ctx: Ctx, start: float, end: float) -> None:
    """The attacker's scans 1 s ahead (inside the stamp window) beside the robot's, 10 Hz."""
    a = ctx.attacker
    periodic(10.0, end, lambda i: a.put("scan", scan(ctx.robot.now() + 1.0, ROOM))).join()


def _ahead_within_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    for key in ("scan_out_of_order", "scan_off_time_line", "scan_invalid"):
        expect(p, delta(b, a, key) == 0, f"{key} +{delta(b, a, key)}")
    return p


FLOOD_TF = tf_message([(1.0, "map", "odom", 0.0)] * 500)  # 500 transforms, one stamp


def _tf_flood(ctx: Ctx, start: float, end: float) -> None:
    periodic(50.0, end, lambda i: ctx.attacker.put("tf", FLOOD_TF)).join()


def _tf_flood_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    # tf_received counts tf_static too: the robot's own mount, once a second.
    got, own = delta(b, a, "tf_received") - sent["tf"], a["_t"] - b.get("_t", a["_t"]) + 1
    expect(p, 0 <= got <= own, f"tf_received {got:+} past the {sent['tf']} sent")
    kept = int(a["inputs"]["tf_transforms"])
    expect(p, kept <= 1024 + 64, f"tf_transforms {kept}")
    return p


def _huge_scans(ctx: Ctx, start: float, end: float) -> None:
    """100,000 beams in a 0.01 rad arc, a new angle_min every message, 1 Hz."""
    n = 100_000
    ranges = np.full(n, 2.0, np.float32)

    def send(i: int) -> None:
        angle = -1.0 + 0.013 * (i + 100 * ctx.round)
        ctx.attacker.put("scan", scan(ctx.robot.now(), ranges, angle_min=angle,
                                      angle_increment=0.01 / n, range_max=10.0))  # fmt: skip

    periodic(1.0, end, send).join()


def _refused_scans_verdict(reason: str) -> Callable[[dict, dict, dict, Ctx], list[str]]:
    def verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
        p: list[str] = []
        bad = delta(b, a, "scan_invalid")
        expect(p, bad == sent["scan"], f"scan_invalid +{bad}, sent {sent['scan']}")
        problem = a["inputs"].get("scan_last_problem", "")
        expect(p, reason in problem, f"scan_last_problem {problem[:120]!r}")
        cache = int(a["inputs"]["tf_static_cache"])
        expect(p, cache <= 64, f"tf_static_cache {cache}")
        return p

    return verdict


def _new_frames(ctx: Ctx, start: float, end: float) -> None:
    """Scans in a new frame every message (one no tf_static names), 100 Hz."""
    base = 1_000_000 * ctx.round
    periodic(100.0, end, lambda i: ctx.attacker.put(
        "scan", scan(ctx.robot.now(), ROOM, frame=f"frame{base + i}"))).join()  # fmt: skip


def _odom_restart(ctx: Ctx, start: float, end: float) -> None:
    """The robot's odometry stops for 0.8 s, then starts again with stamps from 0 (a driver
    or bridge restarted with no new episode); no new goal is sent."""
    robot = ctx.robot
    robot.odom_paused = True
    time.sleep(0.8)
    robot.odom_epoch = time.monotonic()
    robot.odom_paused = False
    time.sleep(max(0.0, end - time.monotonic()))


def _odom_restart_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    expect(
        p, delta(b, a, "odom_time_lines") == 1, f"odom_time_lines +{delta(b, a, 'odom_time_lines')}"
    )
    expect(p, delta(b, a, "goals_dropped") == 1, f"goals_dropped +{delta(b, a, 'goals_dropped')}")
    nav = a["navigation_message"]
    expect(p, nav.startswith("idle") and "new time line" in nav, f"navigation {nav!r}")
    return p


def _huge_goal(ctx: Ctx, start: float, end: float) -> None:
    ctx.attacker.put("goal", goal(time.time(), -5.0, 3.0, frame="x" * 4_000_000))
    time.sleep(max(0.0, end - time.monotonic()))


def _huge_goal_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    # Refused by its size before decoding: counted as undecodable.
    got = delta(b, a, "goal_undecodable")
    expect(p, got == 1, f"goal_undecodable +{got}")
    nav = a["navigation_message"]
    expect(p, nav.startswith("navigating"), f"navigation {nav!r} (the goal must stand)")
    return p


JUNK_RATES = {"scan": 100.0, "odom": 50.0, "image": 10.0, "goal": 10.0, "tf": 10.0}


def _junk(ctx: Ctx, start: float, end: float) -> None:
    threads = [periodic(rate, end, lambda i, t=topic: ctx.attacker.put(t, JUNK))
               for topic, rate in JUNK_RATES.items()]  # fmt: skip
    for t in threads:
        t.join()


def _junk_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    for topic in JUNK_RATES:
        got = delta(b, a, f"{topic}_undecodable")
        expect(p, got == sent[topic], f"{topic}_undecodable +{got}, sent {sent[topic]}")
    expect(p, "last_error" not in a["inputs"], f"last_error {a['inputs'].get('last_error')!r}")
    expect(p, a["inputs"].get("errors") == "0", f"errors {a['inputs'].get('errors')}")
    return p


def _mount_flip(ctx: Ctx, start: float, end: float) -> None:
    """tf_static flipping the lidar's mount by pi, once a second."""
    flipped = tf_message([(0.0, "base_link", "laser", math.pi)])
    periodic(1.0, end, lambda i: ctx.attacker.put("tf_static", flipped)).join()


def _mount_flip_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    got = delta(b, a, "tf_static_refused")
    expect(p, got == sent["tf_static"], f"tf_static_refused +{got}, sent {sent['tf_static']}")
    expect(p, a["inputs_level"] == 2, f"inputs level {a['inputs_level']} (ERROR is 2)")
    expect(p, "latched" in a["inputs_message"], f"inputs {a['inputs_message']!r}")
    return p


def _goal_no_tf(ctx: Ctx, start: float, end: float) -> None:
    """A goal in a frame no transform links to odom."""
    payload = goal(time.time(), 2.0, 0.0, frame=f"nowhere{ctx.round}")
    for _ in range(3):  # repeats of one goal: counted once
        ctx.attacker.put("goal", payload)
        time.sleep(0.03)
    time.sleep(max(0.0, end - time.monotonic()))


def _goal_no_tf_verdict(b: dict, a: dict, sent: dict, ctx: Ctx) -> list[str]:
    p: list[str] = []
    got = delta(b, a, "goals_waiting_for_tf")
    expect(p, got == 1, f"goals_waiting_for_tf +{got}")
    nav = a["navigation_message"]
    expect(p, nav.startswith("idle") and "waiting for tf" in nav, f"navigation {nav!r}")
    return p


ATTACKS = [
    Attack("scans stamped an hour ahead by another peer, a wall ahead", _hour_ahead,
           _hour_ahead_verdict, stop=True, stop_after_s=1.0 + 0.4),
    Attack("another peer's scans 1 s ahead (inside the window)", _ahead_within,
           _ahead_within_verdict, seconds=3.0),
    Attack("tf flood: 500 transforms, one stamp, 50 Hz", _tf_flood, _tf_flood_verdict),
    Attack("100,000-beam scans in a 0.01 rad arc, new angle_min, 1 Hz", _huge_scans,
           _refused_scans_verdict("resampling plan")),
    Attack("a new scan frame_id every message, 100 Hz", _new_frames,
           _refused_scans_verdict("mount is unknown")),
    Attack("odometry restarted from 0 (new time line), no new goal", _odom_restart,
           _odom_restart_verdict, stop=True, stop_after_s=0.5 + 0.2),
    Attack("a goal with a 4 MB frame_id", _huge_goal, _huge_goal_verdict, seconds=3.0),
    Attack("junk on scan 100 Hz, odom 50 Hz, image, goal, tf 10 Hz", _junk, _junk_verdict),
    Attack("tf_static flipping the lidar's mount by pi", _mount_flip, _mount_flip_verdict,
           seconds=3.0),
    Attack("a goal in a frame with no TF to odom", _goal_no_tf, _goal_no_tf_verdict,
           stop=True, stop_after_s=0.3, seconds=3.0),
]  # fmt: skip


# ----------------------------------------------------------------------------------------------
# The soak
# ----------------------------------------------------------------------------------------------


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise OSError(f"no VmRSS for pid {pid}")


def start_runtime(port: int, ns: str, models: Path, log: Path) -> subprocess.Popen[bytes]:
    """``pew-nav run`` with ``models``, connected to the robot's port; stderr to ``log``."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "pew_runtime.cli.dispatch", "run", "--models", str(models),
           "--ns", ns, "--connect", f"tcp/127.0.0.1:{port}"]  # fmt: skip
    with log.open("wb") as err:
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=err, stderr=subprocess.STDOUT)


def _spans_figures(cmds: list[tuple[float, ...]], spans: list[tuple[float, float]]) -> dict:
    """Rate ((n - 1) / (last - first), pooled) and the longest gap (edges included) inside
    ``spans``."""
    intervals, span_s, worst = 0, 0.0, 0.0
    times = np.array([c[0] for c in cmds])
    for a, b in spans:
        inside = times[(times >= a) & (times < b)]
        worst = max(worst, float(np.diff(np.concatenate([[a], inside, [b]])).max()))
        if len(inside) >= 2:
            intervals += len(inside) - 1
            span_s += float(inside[-1] - inside[0])
    return {"rate_hz": intervals / span_s if span_s else math.nan, "max_gap_s": worst,
            "span_s": round(span_s, 1)}  # fmt: skip


def run_soak(seconds: float, models: Path, log: Path, healthy_s: float = 2.5) -> dict[str, Any]:
    """Every attack in turn (at least one round) for ``seconds`` against one ``pew-nav run``;
    the figures and each attack window's verdict."""
    port = free_port()
    ns = f"outside{port}"
    robot_peer = Peer(loopback_config([f"tcp/127.0.0.1:{port}"], []), ns, ROBOT_GID)
    attacker = Peer(
        loopback_config(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]), ns, ATTACKER_GID
    )
    robot = Robot(robot_peer)
    robot.start()
    heard_by_attacker = threading.Event()
    attacker_sub = attacker.session.declare_subscriber(
        attacker.key("cmd_wheels"), lambda s: heard_by_attacker.set()
    )
    proc = start_runtime(port, ns, models, log)
    rss: list[tuple[float, int]] = []
    windows: list[dict[str, Any]] = []
    healthy: list[tuple[float, float]] = []
    stop_sampling = threading.Event()

    def sample_rss() -> None:
        while not stop_sampling.wait(1.0):
            try:
                rss.append((round(time.monotonic() - robot.t0, 1), rss_kib(proc.pid)))
            except OSError:
                return

    try:
        _wait(lambda: robot.commands(), 90, "the runtime never answered", proc)
        # The attacker's link to the runtime (gossip finds it): it hears the commands itself.
        _wait(heard_by_attacker.is_set, 30, "the attacker never reached the runtime", proc)
        robot.goal(50.0)
        _wait(lambda: any(c[1] or c[2] for c in robot.commands()), 30, "never drove", proc)
        sampler = threading.Thread(target=sample_rss, daemon=True)
        sampler.start()
        warm_end = time.monotonic() + min(10.0, max(3.0, seconds / 10))
        time.sleep(max(0.0, warm_end - time.monotonic()))
        rss_start = rss_kib(proc.pid)
        t_start = time.monotonic()
        rnd, goals = 0, 0
        while rnd == 0 or time.monotonic() - t_start < seconds:
            for attack in ATTACKS:
                if rnd > 0 and time.monotonic() - t_start >= seconds:
                    break
                ctx = Ctx(robot, attacker, rnd)
                h0 = time.monotonic()
                time.sleep(healthy_s)  # a healthy stretch first: the verdicts' "before"
                start = time.monotonic()
                healthy.append((h0 + 1.0, start))  # (a goal is taken within its first second)
                before = robot.diag_before(start)
                sent0 = dict(attacker.sent)
                attack.run(ctx, start, start + attack.seconds)
                end = time.monotonic()
                sent = {k: v - sent0.get(k, 0) for k, v in attacker.sent.items()}
                sent.setdefault("scan", 0)
                after = robot.diag_after(end + 0.3)
                cmds = robot.commands(start, end)
                stop_at = start + attack.stop_after_s
                moving = [c for c in cmds if c[1] != 0.0 or c[2] != 0.0]
                problems = attack.verdict(before, after, sent, ctx)
                if attack.stop:
                    late = [c for c in moving if c[0] >= stop_at]
                    expect(problems, not late, f"{len(late)} moving commands after the stop")
                else:
                    share = len(moving) / max(1, len(cmds))
                    expect(problems, share >= 0.5, f"moving in {share:.0%} of commands")
                windows.append({
                    "round": rnd, "attack": attack.name, "stop": attack.stop,
                    "start_s": round(start - robot.t0, 2), "end_s": round(end - robot.t0, 2),
                    "sent": sent, "commands": len(cmds),
                    "moving_share": round(len(moving) / max(1, len(cmds)), 3),
                    "first_zero_after_s": _first_zero_after(cmds, start),
                    **{k: round(v, 4) if isinstance(v, float) else v
                       for k, v in _spans_figures(cmds, [(start, end)]).items()},
                    "problems": problems,
                })  # fmt: skip
                goals += 1
                robot.goal(50.0 + goals)  # a fresh goal: the last one may have ended
            rnd += 1
        time.sleep(healthy_s)
        healthy.append((time.monotonic() - healthy_s + 1.0, time.monotonic()))
        t_end = time.monotonic()
    finally:
        stop_sampling.set()
        robot.stop()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        attacker_sub.undeclare()
        attacker.close()
        robot_peer.close()
    return _report(robot, proc, log, seconds, t_start, t_end, rss_start, rss, windows, healthy)


def _first_zero_after(cmds: list[tuple[float, ...]], start: float) -> float | None:
    """Window start -> the first zero command after which every command is zero (None: the
    robot was moving at the end)."""
    i = len(cmds)
    while i > 0 and cmds[i - 1][1] == 0.0 and cmds[i - 1][2] == 0.0:
        i -= 1
    return None if i == len(cmds) else round(cmds[i][0] - start, 3)


def _report(
    robot: Robot,
    proc: subprocess.Popen[bytes],
    log: Path,
    seconds: float,
    t_start: float,
    t_end: float,
    rss_start: int,
    rss: list[tuple[float, int]],
    windows: list[dict[str, Any]],
    healthy: list[tuple[float, float]],
) -> dict[str, Any]:
    cmds = robot.commands()
    driving = healthy + [(robot.t0 + w["start_s"], robot.t0 + w["end_s"])
                         for w in windows if not w["stop"]]  # fmt: skip
    after_warm = [kib for t, kib in rss if robot.t0 + t >= t_start]
    # Between the attacks: what stays once an attack is over (a leak shows here), as against
    # the peak inside a window (one 4 MB message is briefly held several times over: zenoh's
    # reassembled buffer, its bytes, the decoded string).
    steady = [kib for t, kib in rss if any(a <= robot.t0 + t < b for a, b in healthy)]
    values = [v for c in cmds for v in c[1:]]
    with robot.lock:
        diag_sizes = [size for _, size, _ in robot.diags]
    return {
        "soak_s": seconds,
        "wall_s": round(t_end - t_start, 1),
        "rounds": 1 + max(w["round"] for w in windows),
        "windows": windows,
        "failed_windows": [w for w in windows if w["problems"]],
        "commands": len(cmds),
        "outside_stop_windows": _spans_figures(cmds, driving),
        "healthy_only": _spans_figures(cmds, healthy),
        "all_finite_within_limit": all(
            math.isfinite(v) and abs(v) <= MAX_WHEEL_SPEED for v in values
        ),
        "max_abs_wheel": max((abs(v) for v in values), default=math.nan),
        "rss_start_kib": rss_start,
        "rss_min_kib": min(after_warm, default=rss_start),
        "rss_max_kib": max(after_warm, default=rss_start),
        "rss_between_attacks_min_kib": min(steady, default=rss_start),
        "rss_between_attacks_max_kib": max(steady, default=rss_start),
        "rss_samples_between_attacks": len(steady),
        "rss_kib": rss,
        "diagnostics_heard": len(diag_sizes),
        "diagnostics_max_bytes": max(diag_sizes, default=0),
        "bad_replies": robot.bad_replies,
        "log_bytes": log.stat().st_size,
        "log_tail": log.read_text(errors="replace")[-2000:],
        "runtime_exit": proc.returncode,
    }


def _wait(
    pred: Callable[[], Any], timeout: float, what: str, proc: subprocess.Popen[bytes]
) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        if proc.poll() is not None:
            raise AssertionError(f"{what}: the runtime exited with {proc.returncode}")
        time.sleep(0.05)
    raise AssertionError(what)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--models", type=Path, default=REPO / "models")
    p.add_argument("--log", type=Path, default=Path("outside_robot_runtime.log"))
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    report = run_soak(args.seconds, args.models, args.log)
    text = json.dumps(report, indent=1)
    if args.json:
        args.json.write_text(text)
    brief = {k: v for k, v in report.items() if k not in ("windows", "rss_kib", "log_tail")}
    print(json.dumps(brief, indent=1))
    return 1 if report["failed_windows"] else 0


if __name__ == "__main__":
    sys.exit(main())

"""What ``pew-nav doctor`` heard on the wire, and the runtime config it builds from that.

:class:`Discovery` listens beyond the config's own keys (every key of the robot's layout) and
notes per topic its message type, rate and frame_ids; the liveliness tokens (rmw_zenoh) say
which types the robot's subscriptions take. :func:`propose` turns that into a runtime config
that would work for the robot heard (namespace, remaps, camera or none, raw or compressed
images, the lidar's mount from tf or the config, the odometry's frame, the cmd_vel type, the
rmw_zenoh type hashes), or the list of pieces it could not find. Everything here is wire data:
the number of topics, frames and decode attempts kept is bounded.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pew_runtime.node import robot_profiles
from pew_runtime.node.config import ConfigError, RuntimeConfig, TopicsConfig, toml_value
from pew_runtime.node.tf_buffer import TfBuffer
from pew_runtime.wire.codec import decode
from pew_runtime.wire.rmw_zenoh import LIVELINESS_PREFIX, NO_TYPE_HASH
from pew_runtime.wire.topics import TOPICS, validate_namespace, validate_topic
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
    WheelCommand,
)

MAX_TOPICS = 64  # distinct (topic, type) pairs kept: the wire decides how many there are
MAX_FRAMES = 8  # distinct frame_ids kept per topic
DECODE_SAMPLES = 5  # samples per key decoded (for the type, the frame_ids); later ones counted
# What a bridge-layout key is tried as, in this order (CDR decoding consumes every byte, so a
# payload decodes as one of these at most).
CANDIDATES = (Scan, Odometry, TFMessage, Image, CompressedImage, Clock)
BY_ROS_TYPE = {kind.ROS_TYPE: kind for kind in CANDIDATES}
CMD_TYPES = {Twist.ROS_TYPE: "twist", TwistStamped.ROS_TYPE: "twist-stamped"}


def ros_type_of(dds: str) -> str | None:
    """``sensor_msgs::msg::dds_::LaserScan_`` -> ``sensor_msgs/msg/LaserScan``; None if not one."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


@dataclass
class Heard:
    """One topic with one type, as heard: ``topic`` fully qualified without the leading '/'."""

    topic: str
    ros_type: str
    count: int = 0
    first: float = 0.0
    last: float = 0.0
    decoded: int = 0
    undecodable: int = 0
    frames: set[str] = field(default_factory=set)
    child_frames: set[str] = field(default_factory=set)
    hashes: set[str] = field(default_factory=set)

    def rate_hz(self) -> float:
        span = self.last - self.first
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass
class Discovery:
    """Every key of the robot's layout, as it arrives: offer it each sample (thread-safe)."""

    rmw: bool
    domain: int = 0
    heard: dict[tuple[str, str], Heard] = field(default_factory=dict)
    untyped: dict[str, int] = field(default_factory=dict)  # bridge keys no candidate decodes
    rmw_keys: list[str] = field(default_factory=list)  # rmw_zenoh-looking keys in the bridge layout
    dropped: int = 0  # samples of topics past MAX_TOPICS
    lock: threading.Lock = field(default_factory=threading.Lock)

    def offer(self, key: str, payload: bytes, now: float) -> None:
        if self.rmw:
            parts = key.split("/")
            if len(parts) < 4 or parts[0] != str(self.domain):
                return
            ros_type = ros_type_of(parts[-2])
            if ros_type not in BY_ROS_TYPE:
                return  # a topic the runtime reads none of (rosout, parameter_events, ...)
            topic, chunk = "/".join(parts[1:-2]), parts[-1]
        else:
            topic, chunk = key, ""
            with self.lock:
                if any("::msg::dds_::" in part for part in key.split("/")):
                    if len(self.rmw_keys) < MAX_FRAMES:
                        self.rmw_keys.append(key[:200])
                    return
                ros_type = next((t for (k, t) in self.heard if k == topic), None)
                if ros_type is None and self.untyped.get(topic, 0) >= DECODE_SAMPLES:
                    return  # nothing the runtime reads: stop trying
        with self.lock:
            entry = self.heard.get((topic, ros_type)) if ros_type else None
            skip = entry is not None and entry.decoded + entry.undecodable >= DECODE_SAMPLES
        msg = None
        if not skip:
            for kind in [BY_ROS_TYPE[ros_type]] if ros_type else CANDIDATES:
                try:
                    msg = decode(kind, payload)
                except DecodeError:
                    continue
                ros_type = kind.ROS_TYPE
                break
        with self.lock:
            if ros_type is None:  # a bridge key that decodes as nothing the runtime reads
                if topic in self.untyped or len(self.untyped) < MAX_TOPICS:
                    self.untyped[topic] = self.untyped.get(topic, 0) + 1
                return
            entry = self.heard.get((topic, ros_type))
            if entry is None:
                if len(self.heard) >= MAX_TOPICS:
                    self.dropped += 1
                    return
                entry = self.heard[(topic, ros_type)] = Heard(topic, ros_type, first=now)
            entry.count += 1
            entry.last = now
            if chunk and len(entry.hashes) < MAX_FRAMES:
                entry.hashes.add(chunk[:200])
            if msg is None:
                entry.undecodable += not skip
                return
            entry.decoded += 1
            for attr, into in (("frame_id", entry.frames), ("child_frame_id", entry.child_frames)):
                value = getattr(msg, attr, None)
                if isinstance(value, str) and len(into) < MAX_FRAMES:
                    into.add(value[:200])

    def of_type(self, ros_type: str) -> list[Heard]:
        """Topics heard with ``ros_type`` whose payloads decode as it and whose names are ROS
        names (a topic the runtime could be remapped to)."""
        with self.lock:
            heard = [h for h in self.heard.values() if h.ros_type == ros_type and h.decoded]
        return sorted((h for h in heard if _ros_name(h.topic)), key=lambda h: h.topic)


def _ros_name(topic: str) -> bool:
    try:
        validate_namespace(topic)
    except ValueError:
        return False
    return bool(topic)


@dataclass(frozen=True)
class Entity:
    """A publisher (MP) or subscription (MS) of the robot's graph, from its liveliness token."""

    kind: str
    topic: str  # fully qualified without the leading '/'
    ros_type: str
    hash_chunk: str


def entities(tokens: Iterable[str], own_zid: str = "") -> list[Entity]:
    """The robot's publishers and subscriptions in ``tokens`` (not the session ``own_zid``'s)."""
    out = []
    for token in tokens:
        parts = token.split("/")
        # @ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/...
        if len(parts) < 13 or parts[0] != LIVELINESS_PREFIX or parts[5] not in ("MP", "MS"):
            continue
        ros_type = ros_type_of(parts[10])
        if ros_type is None or parts[2] == own_zid:
            continue
        out.append(Entity(parts[5], parts[9].replace("%", "/").strip("/"), ros_type, parts[11]))
    return out


@dataclass
class Proposal:
    """A runtime config that would work for the robot heard (``toml``), or ``missing``: each
    piece that could not be found, with what to do about it. ``notes``: what was assumed."""

    toml: str | None
    missing: list[str]
    notes: list[str]
    config: RuntimeConfig | None = None


# The keys the doctor decides, always written out (even at their defaults) with the reason.
DECIDED = (
    "namespace",
    "navigation.cmd_vel",
    "navigation.cmd_wheels",
    "navigation.odom_frame",
    "sensors.camera",
    "sensors.image_transport",
    "sensors.mount",
    "tf.base_frame",
    "zenoh.key_layout",
    "zenoh.connect",
)


class _Builder:
    def __init__(self, cfg: RuntimeConfig) -> None:
        self.cfg = cfg
        self.missing: list[str] = []
        self.notes: list[str] = []
        self.why: dict[str, str] = {}  # "section.key" -> comment in the TOML
        self.chosen: dict[str, str] = {}  # role -> topic (fully qualified, no leading '/')

    def pick(self, role: str, candidates: list[str], what: str, required: bool) -> str | None:
        """The topic for ``role``: the configured one if heard, else the only one heard, else
        the only one named as the standard topic is; several: a missing piece."""
        configured = getattr(self.cfg.keys(), role)
        if configured in candidates:
            return configured
        if len(candidates) == 1:
            return candidates[0]
        name = TOPICS[role][0]
        standard = [t for t in candidates if t == name or t.endswith("/" + name)]
        if len(standard) == 1:
            return standard[0]
        if candidates:
            self.missing.append(
                f"{role}: several {what} topics ({', '.join('/' + t for t in candidates)}); "
                f"set topics.{role} to the one the runtime should read"
            )
        elif required:
            self.missing.append(f"{role}: no {what} heard (looked for /{configured} and others)")
        return None


def propose(
    cfg: RuntimeConfig,
    expected: robot_profiles.Expected | None,
    found: Discovery,
    statics: Mapping[str, TfBuffer],
    tokens: list[str],
    own_zid: str,
) -> Proposal:
    """The runtime config for the robot heard, starting from ``cfg`` (what was asked for)."""
    b = _Builder(cfg)
    rmw = cfg.zenoh.key_layout == "rmw_zenoh"
    if not rmw and found.rmw_keys:
        b.missing.append(
            "key layout: the robot's keys look like rmw_zenoh's (e.g. "
            f"{found.rmw_keys[0]}): run the doctor again with zenoh.key_layout = 'rmw_zenoh'"
        )
    graph = entities(tokens, own_zid) if rmw else []

    def topics_of(kind: type) -> list[str]:
        return [h.topic for h in found.of_type(kind.ROS_TYPE)]

    scan = b.pick("scan", topics_of(Scan), Scan.ROS_TYPE, True)
    odom = b.pick("odom", topics_of(Odometry), Odometry.ROS_TYPE, True)
    if scan:
        b.chosen["scan"] = scan
    if odom:
        b.chosen["odom"] = odom

    # The namespace: the scan's topic, when it is the standard name under a prefix the config
    # did not say (a stock robot with a namespace, or none where the config has one).
    namespace = cfg.namespace
    scan_name = TOPICS["scan"][0]
    if scan and scan != cfg.keys().scan and (scan == scan_name or scan.endswith("/" + scan_name)):
        candidate = scan[: -len(scan_name)].rstrip("/")
        try:
            namespace = validate_namespace(candidate)
        except ValueError:
            pass
    b.why["namespace"] = f"the scan is heard on /{scan}" if scan else "from the config"

    # The camera: raw if a raw image is heard, else compressed, else none (lidar-only HL).
    sensors: dict[str, Any] = {}
    raw = b.pick("image", topics_of(Image), Image.ROS_TYPE, False)
    packed = b.pick("image", topics_of(CompressedImage), CompressedImage.ROS_TYPE, False)
    prefer_packed = cfg.sensors.image_transport == "compressed" and packed
    if raw and not prefer_packed:
        b.chosen["image"] = raw
        sensors |= {"camera": True, "image_transport": "raw"}
        b.why["sensors.camera"] = f"sensor_msgs/msg/Image heard on /{raw}"
    elif packed:
        b.chosen["image"] = packed
        sensors |= {"camera": True, "image_transport": "compressed"}
        b.why["sensors.camera"] = f"sensor_msgs/msg/CompressedImage heard on /{packed}"
        b.why["sensors.image_transport"] = "only a compressed image is heard (needs Pillow)"
    elif not any(m.startswith("image:") for m in b.missing):
        sensors |= {"camera": False}
        b.why["sensors.camera"] = "no camera heard: the runtime drives the lidar-only HL (hl-lidar)"

    # TF: the moving tf topic if heard elsewhere than configured; tf_static from its cache.
    tf_topics = [h.topic for h in found.of_type(TFMessage.ROS_TYPE) if h.topic not in statics]
    tf_moving = b.pick("tf", tf_topics, TFMessage.ROS_TYPE, False) if cfg.tf.enabled else None
    if tf_moving:
        b.chosen["tf"] = tf_moving
    static_topic = b.pick("tf_static", sorted(statics), TFMessage.ROS_TYPE, False)
    if static_topic:
        b.chosen["tf_static"] = static_topic

    odom_heard = next((h for h in found.of_type(Odometry.ROS_TYPE) if h.topic == odom), None)
    nav: dict[str, Any] = {}
    if odom_heard is not None and len(odom_heard.frames) == 1:
        (frame,) = odom_heard.frames
        if frame:
            nav["odom_frame"] = frame
            b.why["navigation.odom_frame"] = f"the odometry's header.frame_id on /{odom}"

    tf_changes = _mount(b, cfg, expected, found, scan, odom_heard, statics.get(static_topic or ""))
    sensors |= tf_changes.pop("sensors", {})

    # cmd_vel: what the base subscribes (rmw_zenoh tokens); through the bridge it is not visible.
    subs = [e for e in graph if e.kind == "MS" and e.ros_type in CMD_TYPES]
    cmd = b.pick("cmd_vel", sorted({e.topic for e in subs}), "Twist or TwistStamped", False)
    if cmd:
        types = sorted({CMD_TYPES[e.ros_type] for e in subs if e.topic == cmd})
        if len(types) == 1:
            b.chosen["cmd_vel"] = cmd
            nav["cmd_vel"] = types[0]
            b.why["navigation.cmd_vel"] = (
                f"the base subscribes {next(k for k, v in CMD_TYPES.items() if v == types[0])} "
                f"on /{cmd}"
            )
            wheels = cfg.keys().cmd_wheels
            takes_wheels = any(
                e.kind == "MS" and e.topic == wheels and e.ros_type == WheelCommand.ROS_TYPE
                for e in graph
            )
            nav["cmd_wheels"] = takes_wheels
            b.why["navigation.cmd_wheels"] = (
                f"the base subscribes JointState on /{wheels}"
                if takes_wheels
                else "the base subscribes no JointState wheel command"
            )
        else:
            b.missing.append(f"cmd_vel: /{cmd} is subscribed as both Twist and TwistStamped")
    else:
        where = "through zenoh-bridge-ros2dds" if not rmw else "(no subscription token heard)"
        b.why["navigation.cmd_vel"] = f"the base's type is not visible {where}: from the config"
        b.notes.append(
            f"cmd_vel: the type the base subscribes is not visible {where}; kept "
            f"navigation.cmd_vel = {cfg.navigation.cmd_vel!r} from the config"
        )

    zen: dict[str, Any] = {}
    b.why["zenoh.connect"] = "where the doctor heard the robot"
    b.why["zenoh.key_layout"] = "the layout the robot was heard in"
    if rmw:
        zen |= _type_hash(b, found, graph)
    if b.missing:
        return Proposal(None, b.missing, b.notes)

    topics = _remaps(cfg, namespace, b.chosen)
    try:
        out = dataclasses.replace(
            cfg,
            namespace=namespace,
            navigation=dataclasses.replace(cfg.navigation, **nav),
            sensors=dataclasses.replace(cfg.sensors, **sensors),
            tf=dataclasses.replace(cfg.tf, **tf_changes.get("tf", {})),
            topics=topics,
            zenoh=dataclasses.replace(cfg.zenoh, **zen),
        )
    except ConfigError as exc:  # e.g. no cmd_vel known and cmd_wheels off: nothing would drive
        return Proposal(None, [f"config: {exc}"], b.notes)
    for role in topics.remaps():
        if role in b.chosen:
            b.why[f"topics.{role}"] = f"heard on /{b.chosen[role]}"
    return Proposal(to_toml(out, b.why), [], b.notes, out)


def _mount(
    b: _Builder,
    cfg: RuntimeConfig,
    expected: robot_profiles.Expected | None,
    found: Discovery,
    scan: str | None,
    odom: Heard | None,
    tf: TfBuffer | None,
) -> dict[str, Any]:
    """Where the lidar's mount comes from: tf_static if it holds it, else the config's own
    numbers, else the profile's (said so), else a missing piece."""
    heard = next((h for h in found.of_type(Scan.ROS_TYPE) if h.topic == scan), None)
    if heard is None:
        return {}
    frames = sorted(heard.frames)
    if len(frames) != 1:
        if frames:
            b.missing.append(f"scan: frames {', '.join(frames)} on one topic; one lidar per topic")
        return {}
    frame = frames[0].lstrip("/")
    bases = [cfg.tf.base_frame, *sorted(odom.child_frames if odom else ())]
    for base in bases:
        if frame == base.lstrip("/"):
            b.why["sensors.mount"] = f"the scan is in {base} itself: no mount needed"
            return {"sensors": {"mount": "tf"}, "tf": {"base_frame": base}}
    if tf is not None and cfg.tf.enabled:
        for base in bases:
            pose = tf.static_pose(base, frame)
            if pose is not None:
                b.why["sensors.mount"] = (
                    f"tf_static {base} -> {frame}: ({pose.x:.3f}, {pose.y:.3f}, yaw {pose.yaw:.3f})"
                )
                b.why["tf.base_frame"] = f"the frame tf_static mounts {frame} on"
                return {"sensors": {"mount": "tf"}, "tf": {"base_frame": base}}
    if cfg.sensors.mount == "config":
        b.why["sensors.mount"] = "no tf_static heard: the config's lidar_x/y/yaw"
        return {}
    if expected is not None and expected.lidar_mount is not None and expected.scan_frame == frame:
        x, y, yaw = expected.lidar_mount
        b.why["sensors.mount"] = (
            f"no tf_static to {frame} heard: profile {expected.name}'s mount, not checked on the "
            "wire"
        )
        b.notes.append(
            f"lidar mount: no tf_static to {frame!r}; the config takes profile "
            f"{expected.name}'s ({x:g}, {y:g}, yaw {yaw:g}) unchecked"
        )
        return {"sensors": {"mount": "config", "lidar_x": x, "lidar_y": y, "lidar_yaw": yaw}}
    b.missing.append(
        f"lidar mount: no tf_static {cfg.tf.base_frame} -> {frame!r} heard; run "
        "robot_state_publisher, or set sensors.mount = 'config' and sensors.lidar_x/y/yaw"
    )
    return {}


def _type_hash(b: _Builder, found: Discovery, graph: list[Entity]) -> dict[str, Any]:
    """zenoh.type_hash from the robot's tokens, else from its data keys; both kinds: missing."""
    chunks = {e.hash_chunk for e in graph}
    where = "its liveliness tokens"
    if not chunks:
        with found.lock:
            chunks = set().union(*(h.hashes for h in found.heard.values()))
        where = "its data keys"
    kinds = {"none" if c == NO_TYPE_HASH else "rihs01" for c in chunks if c}
    if len(kinds) > 1:
        b.missing.append(
            "zenoh.type_hash: the robot's graph has entities with and without type hashes "
            "(Humble and a later distro at once); set the one that drives the base"
        )
        return {}
    if not kinds:
        return {}
    mode = kinds.pop()
    b.why["zenoh.type_hash"] = (
        f"{where} carry {NO_TYPE_HASH} (Humble)" if mode == "none" else f"{where} carry RIHS01"
    )
    return {"type_hash": mode}


def _remaps(cfg: RuntimeConfig, namespace: str, chosen: Mapping[str, str]) -> TopicsConfig:
    """The config's remaps, with each topic the doctor chose written relative to
    ``namespace`` where it lies under it, absolute where not, and none where it is standard."""
    prefix = f"{namespace}/" if namespace else ""
    remaps: dict[str, str | None] = dict(cfg.topics.remaps())
    for role, topic in chosen.items():
        standard = TOPICS[role][0]
        if topic == prefix + standard:
            remaps[role] = None
        elif prefix and topic.startswith(prefix):
            remaps[role] = validate_topic(topic[len(prefix) :])
        elif not prefix:
            remaps[role] = validate_topic(topic)
        else:
            remaps[role] = validate_topic("/" + topic)
    return TopicsConfig(**remaps)


def to_toml(cfg: RuntimeConfig, why: Mapping[str, str]) -> str:
    """``cfg`` as TOML: each key the doctor decided (with its reason as a comment) and every
    other key that differs from the defaults, so ``pew-nav run --config`` alone reproduces it."""
    default = RuntimeConfig().to_dict()
    data = cfg.to_dict()
    lines = ["# pew-nav doctor: a runtime config for the robot it heard", ""]

    def line(name: str, value: Any, path: str) -> str:
        text = f"{name} = {toml_value(value)}"
        return f"{text}  # {why[path]}" if path in why else text

    for key, value in data.items():
        if not isinstance(value, dict) and value is not None:
            if key in DECIDED or value != default[key] or key in why:
                lines.append(line(key, value, key))
    for section, values in data.items():
        if not isinstance(values, dict):
            continue
        body = [
            line(k, v, f"{section}.{k}")
            for k, v in values.items()
            if v is not None
            and (f"{section}.{k}" in DECIDED or f"{section}.{k}" in why or v != default[section][k])
            and not (section == "sensors" and k == "image_transport" and not values["camera"])
        ]
        if body:
            lines += ["", f"[{section}]", *body]
    return "\n".join(lines) + "\n"

"""Key expressions: the ROS topic name under a robot's namespace (zenoh-bridge-ros2dds style),
next to the message type each carries, so tools that never open a zenoh session (recorders,
tests) can name topics."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

from pew_runtime.wire.types import (
    Clock,
    Diagnostics,
    GoalPose,
    Image,
    Odometry,
    PewValues,
    Scan,
    Subgoal,
    TFMessage,
    Twist,
    WheelCommand,
)

# ROS 2 name tokens: letters, digits, underscores, not starting with a digit. That also keeps
# zenoh's special characters (* $ ? #) and empty chunks out of every key.
_NS_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

# attribute -> (topic under the namespace, payload type); the reset queryable has no payload.
TOPICS: dict[str, tuple[str, type | None]] = {
    "scan": ("scan", Scan),
    "image": ("camera/image_raw", Image),
    "odom": ("odom", Odometry),
    "goal": ("goal_pose", GoalPose),
    "cmd_wheels": ("cmd_wheels", WheelCommand),
    "cmd_vel": ("cmd_vel", Twist),
    "subgoal": ("pew/subgoal", Subgoal),
    "pew_values": ("pew/values", PewValues),
    "diagnostics": ("diagnostics", Diagnostics),
    "clock": ("clock", Clock),
    "tf": ("tf", TFMessage),  # remap to "/tf" where the robot's TF is not namespaced
    "tf_static": ("tf_static", TFMessage),
    "reset": ("sim/reset", None),  # the sim bridge's reset queryable
}


@dataclass(frozen=True)
class Keys:
    """Every key expression one robot uses."""

    namespace: str
    scan: str
    image: str
    odom: str
    goal: str
    cmd_wheels: str
    cmd_vel: str
    subgoal: str
    pew_values: str
    diagnostics: str
    clock: str
    tf: str
    tf_static: str
    reset: str

    def as_dict(self) -> dict[str, str]:
        return {name: getattr(self, name) for name in TOPICS}


def validate_namespace(ns: str) -> str:
    """Return ``ns`` if it is a usable namespace ("robot0", "fleet/robot0", or "" for none)."""
    if not isinstance(ns, str):
        raise ValueError(f"namespace must be a string, got {type(ns).__name__}")
    if ns == "":
        return ns  # no prefix: a plain ROS 2 robot behind zenoh-bridge-ros2dds without namespace
    if ns.startswith("/") or ns.endswith("/"):
        raise ValueError(f"namespace {ns!r} must not start or end with '/'")
    for token in ns.split("/"):
        if not _NS_TOKEN.fullmatch(token):
            raise ValueError(
                f"namespace {ns!r}: chunk {token!r} must be letters, digits and '_', not "
                "starting with a digit (no wildcards, no empty chunks)"
            )
    return ns


def validate_topic(name: str) -> str:
    """Return ``name`` if it is a usable topic remap: ROS name tokens split by '/', relative
    ("base_scan", "camera/color/image_raw") or absolute ("/tf": no namespace in front)."""
    if not isinstance(name, str) or name in ("", "/"):
        raise ValueError(f"topic must be a non-empty string, got {name!r}")
    try:
        validate_namespace(name.removeprefix("/"))
    except ValueError as exc:
        raise ValueError(f"topic {name!r}: {exc}".replace("namespace ", "name ")) from exc
    return name


def keys(ns: str = "robot0", remap: Mapping[str, str] | None = None) -> Keys:
    """Key expressions under namespace ``ns`` (see docs/design.md section 6).

    ``remap`` replaces the topic of an attribute (``{"scan": "base_scan"}``), as a ROS remap
    does: a relative name stays under the namespace, an absolute one ("/scan") does not.
    """
    ns = validate_namespace(ns)
    prefix = f"{ns}/" if ns else ""
    remap = dict(remap or {})
    unknown = sorted(set(remap) - set(TOPICS))
    if unknown:
        raise ValueError(f"cannot remap unknown topic(s) {unknown}; known: {', '.join(TOPICS)}")
    out = {}
    for name, (topic, _) in TOPICS.items():
        topic = validate_topic(remap.get(name, topic))
        out[name] = topic[1:] if topic.startswith("/") else prefix + topic
    return Keys(namespace=ns, **out)

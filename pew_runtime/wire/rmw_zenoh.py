"""rmw_zenoh's wire layout: key expressions, liveliness tokens and the sample attachment.

Following rmw_zenoh's own design document (github.com/ros2/rmw_zenoh, docs/design.md), so a
ROS 2 robot running ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` talks to the runtime with no bridge:

* data: ``<domain_id>/<fully qualified topic, no leading '/'>/<DDS type name>/<type hash>``,
  e.g. ``0/robot0/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1...``. The hash is REP
  2016's RIHS01 of the message definition (computed by the rosbags typestore). Subscriptions
  put ``*`` in the hash chunk, so a Humble robot's ``TypeHashNotSupported`` matches too;
  publications carry the exact hash.
* graph: one liveliness token per node and per publisher / subscription, so ``ros2 node
  list`` and ``ros2 topic list`` on the robot see the runtime:
  ``@ros2_lv/<domain>/<session zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``
  and ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP|MS/<enclave>/<namespace>/<node>/
  <topic>/<type>/<hash>/<qos>``, names mangled (``/`` -> ``%``, empty -> ``%``), QoS in
  rmw_zenoh's compact form with defaults left empty (``::,<depth>:,:,:,,``: reliable,
  volatile, keep-last ``depth``).
* attachment on every published sample: sequence number (int64 LE), source timestamp
  (int64 LE, ns since the epoch), GID length (1 byte, 16) and the publisher's 16-byte GID.
  The GID is rmw_zenoh's: XXH3-128 of the publisher's liveliness token (:func:`gid_of`).
"""

from __future__ import annotations

import dataclasses
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass

import xxhash
import zenoh

from pew_runtime.wire.ros import TYPESTORE
from pew_runtime.wire.topics import Keys

LIVELINESS_PREFIX = "@ros2_lv"
DEFAULT_DEPTH = 10
_ATTACHMENT = struct.Struct("<qqB16s")


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/LaserScan`` -> ``sensor_msgs::msg::dds_::LaserScan_`` (CDR's name)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


# What a distro's rmw_zenoh writes where a type hash goes, in data keys and liveliness tokens:
# REP 2016's RIHS01 hash from Iron on (Jazzy), a fixed word on Humble, which has no type hashes.
TYPE_HASHES = ("rihs01", "none")
NO_TYPE_HASH = "TypeHashNotSupported"


def type_hash(ros_type: str, hashes: str = "rihs01") -> str:
    """REP 2016's ``RIHS01_<sha256>`` of the type's definition; ``hashes="none"``: Humble's
    ``TypeHashNotSupported``."""
    if hashes not in TYPE_HASHES:
        raise ValueError(f"type hashes are one of {', '.join(TYPE_HASHES)}, got {hashes!r}")
    return NO_TYPE_HASH if hashes == "none" else str(TYPESTORE.hash_rihs01(ros_type))


def mangle(name: str) -> str:
    """A name in a liveliness key: every '/' as '%'; an empty name is '%'."""
    return name.replace("/", "%") if name else "%"


def qos_keyexpr(depth: int = DEFAULT_DEPTH) -> str:
    """rmw_zenoh's compact QoS with every field at its default but the keep-last depth."""
    return f"::,{depth}:,:,:,,"


def data_key(
    domain: int, topic: str, ros_type: str, *, any_hash: bool = False, hashes: str = "rihs01"
) -> str:
    """The key a ROS 2 topic's samples travel on (``topic`` fully qualified, '/...')."""
    hash_chunk = "*" if any_hash else type_hash(ros_type, hashes)
    return f"{domain}/{topic.strip('/')}/{dds_type_name(ros_type)}/{hash_chunk}"


@dataclass(frozen=True)
class Node:
    """The runtime as a ROS 2 node in the graph."""

    domain: int
    zid: str  # the zenoh session id, as rmw_zenoh prints it (lower-case hex)
    name: str = "pew_runtime"
    namespace: str = ""  # "/robot0" or ""
    node_id: int = 0
    hashes: str = "rihs01"  # what its tokens carry for a type hash (TYPE_HASHES)

    def token(self) -> str:
        return (
            f"{LIVELINESS_PREFIX}/{self.domain}/{self.zid}/{self.node_id}/{self.node_id}/NN/%/"
            f"{mangle(self.namespace)}/{self.name}"
        )

    def entity_token(
        self, entity_id: int, kind: str, topic: str, ros_type: str, depth: int = DEFAULT_DEPTH
    ) -> str:
        """``kind``: ``MP`` (publisher) or ``MS`` (subscription); ``topic`` fully qualified."""
        if kind not in ("MP", "MS"):
            raise ValueError(f"entity kind must be MP or MS, got {kind!r}")
        return (
            f"{LIVELINESS_PREFIX}/{self.domain}/{self.zid}/{self.node_id}/{entity_id}/{kind}/%/"
            f"{mangle(self.namespace)}/{self.name}/{mangle(topic)}/{dds_type_name(ros_type)}/"
            f"{type_hash(ros_type, self.hashes)}/{qos_keyexpr(depth)}"
        )


def gid_of(token: str) -> bytes:
    """An entity's GID as rmw_zenoh makes it: XXH3-128 (seed 0) of its liveliness token, the
    low 64 bits then the high 64, each little-endian, so ``ros2 topic info -v`` shows ours."""
    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


class Attachment:
    """The attachment of one publisher's samples: call it for the next one (thread-safe)."""

    def __init__(self, gid: bytes) -> None:
        if len(gid) != 16:
            raise ValueError(f"a GID is 16 bytes, got {len(gid)}")
        self.gid = gid
        self._seq = 0
        self._lock = threading.Lock()

    def __call__(self) -> bytes:
        with self._lock:
            self._seq += 1
            seq = self._seq
        return _ATTACHMENT.pack(seq, time.time_ns(), 16, self.gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an rmw_zenoh attachment."""
    if len(data) != _ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment is {_ATTACHMENT.size} bytes, got {len(data)}")
    seq, stamp, n, gid = _ATTACHMENT.unpack(data)
    if n != 16:
        raise ValueError(f"GID length byte is {n}, expected 16")
    return seq, stamp, gid


def sample_source(attachment: bytes | None, source_info: object = None) -> str:
    """Who published a sample, as a short string: ``gid:<hex>`` from an rmw_zenoh attachment,
    else ``zid:<zid>/<eid>`` from zenoh's source info, else ``""`` (unknown: a zenoh-bridge-ros2dds
    sample carries neither). Wire data: a malformed attachment is just no GID."""
    if attachment is not None:
        try:
            return "gid:" + parse_attachment(attachment)[2].hex()
        except (ValueError, struct.error):
            pass
    source_id = getattr(source_info, "source_id", None)
    if source_id is not None:
        return f"zid:{source_id.zid}/{source_id.eid}"[:80]
    return ""


def rmw_keys(
    k: Keys, domain: int, types: Mapping[str, str], *, any_hash: bool, hashes: str = "rihs01"
) -> Keys:
    """``k`` (bridge layout: ``robot0/scan``) with every typed role on its rmw_zenoh data key;
    roles missing from ``types`` keep their key."""
    changes = {
        role: data_key(domain, "/" + getattr(k, role), ros_type, any_hash=any_hash, hashes=hashes)
        for role, ros_type in types.items()
    }
    return dataclasses.replace(k, **changes)


class TypeHashError(ValueError):
    """The robot's type-hash convention could not be told from its liveliness tokens."""


def token_type_hash(token: str) -> str | None:
    """``"rihs01"`` or ``"none"`` for a publisher or subscription token (MP/MS), else None."""
    parts = token.split("/")
    # @ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>
    if len(parts) < 13 or parts[0] != LIVELINESS_PREFIX or parts[5] not in ("MP", "MS"):
        return None
    chunk = parts[11]
    if chunk == NO_TYPE_HASH:
        return "none"
    return "rihs01" if chunk.startswith("RIHS01_") else None


def robot_type_hashes(tokens: list[str], own_zid: str = "") -> str:
    """The type-hash convention of the ROS 2 entities behind ``tokens`` (not the session
    ``own_zid``'s): one of TYPE_HASHES; TypeHashError when none speaks or they disagree."""
    seen = {
        kind
        for t in tokens
        if (kind := token_type_hash(t)) is not None and t.split("/")[2] != own_zid
    }
    if not seen:
        raise TypeHashError(
            "no ROS 2 publisher or subscription answered on the liveliness graph, so its type "
            "hashes are unknown: start the robot first or set zenoh.type_hash"
        )
    if len(seen) > 1:
        raise TypeHashError(
            "the robot's graph has entities with and without type hashes (Humble and a later "
            "distro at once); set zenoh.type_hash to the one that drives the base"
        )
    return seen.pop()


def discover_type_hashes(session: zenoh.Session, domain: int, timeout_s: float) -> str:
    """Ask the liveliness graph of ``domain`` which type-hash convention its entities use."""
    replies = session.liveliness().get(f"{LIVELINESS_PREFIX}/{domain}/**", timeout=timeout_s)
    tokens = [str(r.ok.key_expr) for r in replies if r.ok is not None]
    return robot_type_hashes(tokens, str(session.zid()))


class Graph:
    """The runtime's liveliness tokens (node, publishers, subscriptions) on one session."""

    def __init__(
        self,
        session: zenoh.Session,
        node: Node,
        subscriptions: Mapping[str, tuple[str, str]],
        publications: Mapping[str, tuple[str, str]],
    ) -> None:
        """``subscriptions``/``publications``: role -> (fully qualified topic, ROS type)."""
        self.node = node
        self.tokens = [node.token()]
        self.attachments: dict[str, Attachment] = {}
        entity = 1
        for _role, (topic, ros_type) in subscriptions.items():
            self.tokens.append(node.entity_token(entity, "MS", topic, ros_type))
            entity += 1
        for role, (topic, ros_type) in publications.items():
            token = node.entity_token(entity, "MP", topic, ros_type)
            self.tokens.append(token)
            self.attachments[role] = Attachment(gid_of(token))
            entity += 1
        liveliness = session.liveliness()
        self._declared = [liveliness.declare_token(t) for t in self.tokens]

    def close(self) -> None:
        for token in self._declared:
            try:
                token.undeclare()
            except zenoh.ZError:  # the session went first: its tokens went with it
                pass
        self._declared.clear()

"""Record what a robot's stack says on zenoh as a rosbag2 bag (MCAP, ROS 2 CDR).

``BagRecorder(session, path, topics)`` subscribes to the given keys and writes every payload
as received (it already is ROS 2 CDR) into ``path/``: ``metadata.yaml`` plus one ``.mcap``
file whose schemas carry the full message definitions (rosbags' writer embeds them, with their
RIHS01 type hashes), so ``ros2 bag info/play``, mcap-ros2-support and Foxglove read it as they
read a bag recorded on the robot. Topic names are the ROS names of the keys (``/robot0/scan``).
Log times are the recorder's wall clock (ns since the epoch), in arrival order.

A recorder never stops what feeds it: when the bag cannot grow (disk full, a file-size limit)
or its writer fails in any other way, recording ends at that message, the failure goes once to
``on_failure`` (default: one line on stderr), and every later :meth:`BagRecorder.write` returns
at once, so the runtime's inputs, which hand their payloads to it, keep flowing.

``metadata.yaml`` says which ROS 2 distro the robot ran (``ros_distro``) when the recorder is
told (``ros_distro="jazzy"``); rosbags' writer writes ``rosbags`` there, and the recorder
rewrites that one line after the writer closed. Each topic's ``type_description_hash`` (its
RIHS01) is rosbags' own. Not written: the MCAP channels' ``topic_type_hash`` metadata that
rosbag2's own MCAP plugin adds (rosbags' MCAP writer gives a channel ``offered_qos_profiles``
only and no way to add to it), and the MCAP file's embedded copy of the metadata keeps
``ros_distro: rosbags``; ``ros2 bag info`` reads ``metadata.yaml``.

Beside them ``pew_nav.json`` keeps what a replay needs: the runtime's resolved config and the
key of every recorded topic with its role (``scan``, ``cmd_wheels``, ...). rosbag2 ignores
other files in a bag directory; the same JSON is also in ``metadata.yaml``'s ``custom_data``.
"""

from __future__ import annotations

import json
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer

from pew_runtime.cli.files import UserFileError, read_user_text
from pew_runtime.wire.mcap_read import McapError, McapMessages
from pew_runtime.wire.ros import TYPESTORE
from pew_runtime.wire.topics import Keys

SIDECAR = "pew_nav.json"
# The runtime's inputs: recorded by the runtime itself, in the order its streams received them.
INPUT_ROLES = frozenset({"scan", "image", "odom", "goal", "clock", "tf", "tf_static"})
# rosbags writes metadata versions 8 and 9; 8 is the older, so the more ROS releases' ``ros2 bag``
# read it. The .mcap file alone is readable by any MCAP tool either way.
BAG_VERSION = 8


# The QoS each topic is offered with, as rosbag2 records it per topic (``ros2 bag play`` offers
# the same): rclcpp's default profile (reliable, volatile, keep last 10), and for
# ``tf_static`` what robot_state_publisher offers, a latched topic (transient local, depth 1),
# so a replay hands the static transforms to subscribers that join late.
_DEFAULT_TIME = QosTime(0, 0)


def _qos(depth: int, durability: QosDurability) -> Qos:
    return Qos(
        QosHistory.KEEP_LAST,
        depth,
        QosReliability.RELIABLE,
        durability,
        _DEFAULT_TIME,
        _DEFAULT_TIME,
        QosLiveliness.AUTOMATIC,
        _DEFAULT_TIME,
        False,
    )


DEFAULT_QOS = _qos(10, QosDurability.VOLATILE)
LATCHED_QOS = _qos(1, QosDurability.TRANSIENT_LOCAL)
LATCHED_ROLES = frozenset({"tf_static"})
ROSBAGS_DISTRO_LINE = "  ros_distro: rosbags"  # what rosbags' writer puts in metadata.yaml
_DISTRO = re.compile(r"[a-z][a-z0-9_]{0,31}")


class BagError(ValueError):
    """A bag that cannot be written or read (the message says which and why)."""


@dataclass(frozen=True)
class BagTopic:
    role: str  # the Keys attribute: scan, image, odom, goal, clock, tf, cmd_wheels, ...
    key: str  # the zenoh key expression
    ros_type: str  # e.g. sensor_msgs/msg/LaserScan


def stack_topics(k: Keys, cmd_vel_type: str | None) -> list[BagTopic]:
    """Every topic the stack publishes or reads: the robot's sensors, goal, clock and TF, and
    the runtime's commands, subgoals, PEW values and diagnostics."""
    from pew_runtime.wire.topics import TOPICS

    out = []
    for role, (_, kind) in TOPICS.items():
        if kind is None:
            continue  # the reset queryable has no payload type
        ros_type = kind.ROS_TYPE
        if role == "cmd_vel":
            if cmd_vel_type is None:
                continue
            ros_type = cmd_vel_type
        out.append(BagTopic(role, getattr(k, role), ros_type))
    return out


def ros_topic(key: str) -> str:
    return "/" + key


def _print_failure(path: Path, exc: BaseException) -> None:
    print(f"recording to {path} stopped: {type(exc).__name__}: {exc}", file=sys.stderr)


class BagRecorder:
    """Subscribe to ``topics`` on ``session`` and write them to a new bag at ``path``.

    ``on_failure(exc)`` is called once, outside the recorder's lock, when the bag cannot be
    written any more (:attr:`failure` then holds the error); it may be set after construction.
    """

    def __init__(
        self,
        session: zenoh.Session,
        path: str | Path,
        topics: list[BagTopic],
        extra: Mapping[str, Any] | None = None,
        tapped: frozenset[str] = frozenset(),
        on_failure: Callable[[BaseException], None] | None = None,
        ros_distro: str | None = None,
    ) -> None:
        """``tapped``: roles not subscribed here but handed to :meth:`write` by their consumer
        (the runtime's inputs, ``Inputs.set_tap``), so the bag holds them in the order the
        runtime received them, which is what a bit-exact replay needs. ``ros_distro``: the
        robot's ROS 2 distro ("humble", "jazzy") for metadata.yaml; None keeps rosbags'."""
        if ros_distro is not None and not _DISTRO.fullmatch(ros_distro):
            raise BagError(f"ros_distro must be a distro name like 'jazzy', got {ros_distro!r}")
        self.ros_distro = ros_distro
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"--record {self.path}: already exists (a bag is a new directory)")
        if not self.path.parent.is_dir():
            raise BagError(f"--record {self.path}: no directory {self.path.parent}")
        self._lock = threading.Lock()
        self.on_failure = on_failure
        self.failure: BaseException | None = None
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self._closed = False
        self.counts: dict[str, int] = {}
        sidecar = {
            "format": 1,
            "topics": [{"role": t.role, "key": t.key, "type": t.ros_type} for t in topics],
            **(extra or {}),
        }
        try:
            self._writer.open()
            self._writer.set_custom_data("pew_nav", json.dumps(sidecar, sort_keys=True))
            text = json.dumps(sidecar, indent=2, sort_keys=True) + "\n"
            (self.path / SIDECAR).write_text(text)
        except OSError as exc:
            raise BagError(f"--record {self.path}: cannot write the bag: {exc}") from exc
        self._connections = {}
        for t in topics:
            qos = LATCHED_QOS if t.role in LATCHED_ROLES else DEFAULT_QOS
            self._connections[t.key] = self._writer.add_connection(
                ros_topic(t.key), t.ros_type, typestore=TYPESTORE, offered_qos_profiles=(qos,)
            )
            self.counts[t.role] = 0
        self._by_role = {t.role: self._connections[t.key] for t in topics}
        self._subscribers = [
            session.declare_subscriber(t.key, self._on_sample(t))
            for t in topics
            if t.role not in tapped
        ]

    def write(self, role: str, payload: bytes | bytearray | memoryview) -> None:
        """One message of ``role``, now (thread-safe; after close, ignored)."""
        connection = self._by_role.get(role)
        if connection is None:
            return
        self._write(role, connection, payload)

    def _write(self, role: str, connection: Any, payload: bytes | bytearray | memoryview) -> None:
        with self._lock:
            if self._closed:
                return
            try:
                self._writer.write(connection, time.time_ns(), bytes(payload))
            except Exception as exc:  # disk full, EFBIG, ...: the recording ends, nothing else
                failed = self._end_after(exc)
            else:
                self.counts[role] += 1
                return
        self._report(failed)

    def _end_after(self, exc: BaseException) -> BaseException:
        """Under the lock: stop recording for good after ``exc``. The writer is closed once
        so the file is let go of; on a full disk that close fails too, and the bag then
        lacks its summary (the messages flushed before the failure stay readable)."""
        self._closed = True
        self.failure = exc
        try:
            self._writer.close()
        except Exception:  # the same full disk; the failure that counts is ``exc``
            pass
        return exc

    def _report(self, exc: BaseException) -> None:
        report = self.on_failure
        try:
            if report is None:
                _print_failure(self.path, exc)
            else:
                report(exc)
        except Exception:  # reporting must never reach whoever handed the message over
            pass

    def _on_sample(self, topic: BagTopic) -> Any:
        connection = self._connections[topic.key]

        def on_sample(sample: zenoh.Sample) -> None:
            self._write(topic.role, connection, sample.payload.to_bytes())

        return on_sample

    def close(self) -> None:
        """Stop recording and finish the files (metadata.yaml is written here); a failure to
        finish them goes to ``on_failure`` like any other, it is not raised."""
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.close()
                self._set_distro()
            except Exception as exc:  # a full disk at the last write
                self.failure = failed = exc
            else:
                return
        self._report(failed)

    def _set_distro(self) -> None:
        """metadata.yaml's ``ros_distro`` line, rosbags' ``rosbags``, as :attr:`ros_distro`
        (rewritten whole through a temporary file, so a failure leaves rosbags' file)."""
        if self.ros_distro is None:
            return
        meta = self.path / "metadata.yaml"
        lines = meta.read_text("utf-8").split("\n")
        at = [i for i, line in enumerate(lines) if line == ROSBAGS_DISTRO_LINE]
        if len(at) != 1:
            raise BagError(f"{meta}: no single '{ROSBAGS_DISTRO_LINE.strip()}' line to set")
        lines[at[0]] = f"  ros_distro: {self.ros_distro}"
        tmp = meta.with_suffix(".yaml.tmp")
        tmp.write_text("\n".join(lines), "utf-8")
        tmp.replace(meta)

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class BagMessage:
    role: str
    log_time_ns: int
    payload: bytes


def read_bag(path: str | Path) -> tuple[dict[str, Any], Iterator[BagMessage]]:
    """The sidecar (config, topics) and the bag's messages in the order they were recorded,
    streamed one at a time from its one ``.mcap`` file with every chunk and record bounded
    (:mod:`pew_runtime.wire.mcap_read`); a bag over a limit or damaged raises
    :class:`BagError` when the iteration reaches it."""
    path = Path(path)
    try:
        sidecar = json.loads(read_user_text(path / SIDECAR))
    except UserFileError as exc:
        raise BagError(f"{path}/{SIDECAR} {exc}") from None
    except OSError as exc:
        raise BagError(f"{path}: no {SIDECAR} (not recorded by pew-nav --record?)") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BagError(f"{path}/{SIDECAR}: not valid JSON: {exc}") from exc
    if not isinstance(sidecar, dict):
        raise BagError(f"{path}/{SIDECAR}: not a JSON object")
    topics = sidecar.get("topics", [])
    if not isinstance(topics, list) or not all(
        isinstance(t, dict) and isinstance(t.get("key"), str) and isinstance(t.get("role"), str)
        for t in topics
    ):
        raise BagError(f"{path}/{SIDECAR}: 'topics' must be a list of {{key, role}} objects")
    roles = {ros_topic(t["key"]): t["role"] for t in topics}
    files = sorted(path.glob("*.mcap"))
    if len(files) != 1:
        raise BagError(f"{path}: expected one .mcap file, found {len(files)}")

    def messages() -> Iterator[BagMessage]:
        try:
            for message in McapMessages(files[0], frozenset(roles)):
                yield BagMessage(roles[message.topic], message.log_time_ns, message.data)
        except McapError as exc:
            raise BagError(f"cannot read the bag: {exc}") from None
        except OSError as exc:
            raise BagError(f"{path}: cannot read the bag: {exc}") from None

    return sidecar, messages()

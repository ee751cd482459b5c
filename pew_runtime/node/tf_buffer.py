"""A small planar TF buffer: ``tf`` and ``tf_static`` in, ``lookup(target, source)`` out.

What the runtime needs of TF is little: bring a goal from the frame it was given in (RViz sends
``map``) into the odometry frame through ``map -> odom`` (which localisation keeps moving), and
read the lidar's mount on ``base_link`` from ``tf_static``. So transforms are kept in the plane
(x, y, yaw; a tilted mount's roll and pitch are dropped), dynamic ones for ``buffer_s`` seconds
of their own stamps and at most :data:`MAX_HISTORY` per frame (``lookup(..., stamp=t)``
interpolates between the two around ``t``; without a stamp the newest is used; a transform with
the newest one's stamp replaces it), static ones for ever.

Static means static: the first ``tf_static`` transform of a frame is latched. A different one
for that frame later (another parent, another pose, or the frame sent on ``tf`` as if it moved)
is refused and counted (``static_refused``, the reason in ``last_problem``), so no peer can
turn the lidar's mount mid-run; a robot whose URDF changed restarts the runtime.

A lookup walks the tree of frames in either direction, so ``lookup("odom", "map")`` works from
a ``map -> odom`` transform.

Thread safety: one lock around every read and write; callers are zenoh's callback threads and
the runtime's loops. Bad messages are counted, never raised.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import OrderedDict, deque
from collections.abc import Iterable
from dataclasses import dataclass

from pew_runtime.wire.codec import decode
from pew_runtime.wire.types import DecodeError, TFMessage, Transform
from pew_runtime.wire.validate import MAX_FRAME_ID, clip, name

MAX_FRAMES = 256  # a robot's tree has tens; beyond this a publisher is misbehaving
# Transforms kept per moving frame whatever their stamps (10 s of a 100 Hz publisher): bounds
# memory and the cost of a lookup under a flood of distinct stamps.
MAX_HISTORY = 1024
MAX_PER_MESSAGE = MAX_FRAMES  # transforms read from one message; the rest are refused
MAX_STATIC_CACHE = 64  # (target, source) pairs whose static pose is cached (least recent go)
STATIC_TOLERANCE = 1e-6  # m / rad: a re-sent static transform within this is the same one


@dataclass(frozen=True)
class Pose2D:
    """A planar rigid transform: the child's pose (x, y, yaw) in the parent frame."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def compose(self, other: Pose2D) -> Pose2D:
        """``self * other``: ``other`` (given in self's child frame) in self's parent frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            _wrap(self.yaw + other.yaw),
        )

    def inverse(self) -> Pose2D:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(-(c * self.x + s * self.y), s * self.x - c * self.y, _wrap(-self.yaw))

    def apply(self, x: float, y: float) -> tuple[float, float]:
        """A point given in the child frame, in the parent frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.x + c * x - s * y, self.y + s * x + c * y


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class TfBuffer:
    def __init__(self, buffer_s: float = 10.0) -> None:
        self.buffer_s = buffer_s
        self._lock = threading.Lock()
        # child -> (parent, is_static); a frame has one parent in a TF tree.
        self._parent: dict[str, tuple[str, bool]] = {}
        self._static: dict[str, Pose2D] = {}
        self._dynamic: dict[str, deque[tuple[float, Pose2D]]] = {}
        self.version = 0  # bumps on every change of the tree or a static transform
        # Keyed by frame names from the wire (a scan's frame_id): bounded, least recent out.
        self._static_cache: OrderedDict[tuple[str, str], tuple[int, Pose2D | None]] = OrderedDict()
        self.received = self.undecodable = self.invalid = self.static_refused = 0
        self.last_problem = ""

    # ------------------------------------------------------------------------------ input
    def offer_bytes(self, payload: bytes | bytearray | memoryview, static: bool) -> None:
        try:
            msg = decode(TFMessage, bytes(payload))
        except DecodeError as exc:
            with self._lock:
                self.received += 1
                self.undecodable += 1
                self.last_problem = f"undecodable: {exc}"
            return
        self.add(msg.transforms, static)

    def add(self, transforms: Iterable[Transform], static: bool) -> None:
        with self._lock:
            self.received += 1
            for i, t in enumerate(transforms):
                if i >= MAX_PER_MESSAGE:
                    self.invalid += 1
                    self.last_problem = clip(
                        f"more than {MAX_PER_MESSAGE} transforms in one message: the rest refused"
                    )
                    break
                problem = self._problem(t) or self._store(t, static)
                if problem:
                    self.invalid += 1
                    self.last_problem = clip(problem)

    def _problem(self, t: Transform) -> str:
        parent, child = name(t.frame_id), name(t.child_frame_id)
        if not t.frame_id or not t.child_frame_id or t.frame_id == t.child_frame_id:
            return f"transform {parent} -> {child}: needs two frames"
        if max(len(t.frame_id), len(t.child_frame_id)) > MAX_FRAME_ID:
            return f"transform {parent} -> {child}: a frame name over {MAX_FRAME_ID} characters"
        if not all(math.isfinite(v) for v in (t.x, t.y, t.yaw, t.stamp)):
            return f"transform {parent} -> {child} not finite"
        if _strip(t.child_frame_id) not in self._parent and len(self._parent) >= MAX_FRAMES:
            return f"more than {MAX_FRAMES} frames: {child} dropped"
        return ""

    def _store(self, t: Transform, static: bool) -> str:
        """Keep ``t``; the reason it is refused ('' if it is not)."""
        child, parent = _strip(t.child_frame_id), _strip(t.frame_id)
        pose = Pose2D(t.x, t.y, _wrap(t.yaw))
        link = self._parent.get(child)
        if link is not None and link[1]:  # latched: only the same static transform again
            latched = self._static[child]
            if static and link[0] == parent and _same(latched, pose):
                return ""
            self.static_refused += 1
            return (
                f"tf_static {name(link[0])} -> {name(child)} is latched at ({latched.x:.4g}, "
                f"{latched.y:.4g}, {latched.yaw:.4g} rad); a {'static' if static else 'moving'} "
                f"{name(parent)} -> {name(child)} at ({pose.x:.4g}, {pose.y:.4g}, "
                f"{pose.yaw:.4g} rad) refused (restart the runtime for a new mount)"
            )
        if link != (parent, static):
            self._parent[child] = (parent, static)
            self._dynamic.pop(child, None)
            self.version += 1
        if static:
            self._static[child] = pose
            self.version += 1
            return ""
        history = self._dynamic.get(child)
        if history is None:
            history = self._dynamic[child] = deque(maxlen=MAX_HISTORY)
        if history and t.stamp <= history[-1][0]:
            if t.stamp == history[-1][0]:
                history[-1] = (t.stamp, pose)  # the same instant again: the newer word stands
                return ""
            if history[-1][0] - t.stamp > self.buffer_s:
                history.clear()  # the publisher's clock went back (a restart): a new time line
            else:
                return ""  # late and out of order: the newer one stands
        history.append((t.stamp, pose))
        while history and history[-1][0] - history[0][0] > self.buffer_s:
            history.popleft()
        return ""

    # ----------------------------------------------------------------------------- lookup
    def lookup(self, target: str, source: str, stamp: float | None = None) -> Pose2D | None:
        """``source``'s pose in ``target`` (None if no chain of known transforms links them)."""
        target, source = _strip(target), _strip(source)
        if target == source:
            return Pose2D()
        with self._lock:
            up_source = self._chain(source, stamp)
            up_target = self._chain(target, stamp)
        if up_source is None or up_target is None:
            return None
        # Each chain: frame -> (pose of frame in root) for every ancestor; meet at the first
        # frame both reach.
        for frame, source_in in up_source.items():
            if frame in up_target:
                return up_target[frame].inverse().compose(source_in)
        return None

    def _chain(self, frame: str, stamp: float | None) -> dict[str, Pose2D] | None:
        """Every ancestor of ``frame`` (itself first) with ``frame``'s pose in it."""
        out = {frame: Pose2D()}
        pose = Pose2D()
        for _ in range(MAX_FRAMES):
            link = self._parent.get(frame)
            if link is None:
                return out
            parent, static = link
            step = self._static.get(frame) if static else self._at(frame, stamp)
            if step is None:
                return out  # a frame whose transforms aged out: the chain stops here
            pose = step.compose(pose)
            frame = parent
            if frame in out:
                return out  # a loop in a misbehaving publisher's tree
            out[frame] = pose
        return out

    def _at(self, child: str, stamp: float | None) -> Pose2D | None:
        history = self._dynamic.get(child)
        if not history:
            return None
        if stamp is None or stamp >= history[-1][0]:
            return history[-1][1]
        stamps = [s for s, _ in history]
        i = bisect.bisect_left(stamps, stamp)
        if i == 0:
            return history[0][1] if stamps[0] - stamp < 1e-9 else None
        (s0, a), (s1, b) = history[i - 1], history[i]
        f = (stamp - s0) / (s1 - s0) if s1 > s0 else 1.0
        return Pose2D(
            a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), _wrap(a.yaw + f * _wrap(b.yaw - a.yaw))
        )

    def static_pose(self, target: str, source: str) -> Pose2D | None:
        """``source``'s pose in its ancestor ``target`` through static transforms only (the
        lidar's mount on base_link), cached until the tree changes: asked for on every scan."""
        key = (target, source)
        with self._lock:
            cache = self._static_cache
            cached = cache.get(key)
            if cached is not None and cached[0] == self.version:
                cache.move_to_end(key)
                return cached[1]
            version, frame, pose, found = self.version, _strip(source), Pose2D(), None
            target = _strip(target)
            for _ in range(MAX_FRAMES):
                if frame == target:
                    found = pose
                    break
                link = self._parent.get(frame)
                if link is None or not link[1]:
                    break  # not below target, or a moving link: not a mount
                pose = self._static[frame].compose(pose)
                frame = link[0]
            cache[key] = (version, found)
            cache.move_to_end(key)
            while len(cache) > MAX_STATIC_CACHE:
                cache.popitem(last=False)
        return found

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {
                "received": self.received,
                "undecodable": self.undecodable,
                "invalid": self.invalid,
                "static_refused": self.static_refused,  # included in invalid
                "frames": len(self._parent),
                "transforms": sum(len(h) for h in self._dynamic.values()) + len(self._static),
                "static_cache": len(self._static_cache),
            }


def _same(a: Pose2D, b: Pose2D) -> bool:
    return (
        abs(a.x - b.x) <= STATIC_TOLERANCE
        and abs(a.y - b.y) <= STATIC_TOLERANCE
        and abs(_wrap(a.yaw - b.yaw)) <= STATIC_TOLERANCE
    )


def _strip(frame: str) -> str:
    """tf2 ignores a leading '/' (ROS 1 habit): "/map" and "map" are one frame."""
    return frame[1:] if frame.startswith("/") else frame

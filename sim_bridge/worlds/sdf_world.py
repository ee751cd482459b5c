"""Gazebo SDF world files (``.world``, ``.sdf``) as worlds of boxes.

What is read: the one ``<world>`` of an SDF 1.6-1.10 file; every ``<model>`` in it (nested
models too) with its ``<link>`` and ``<collision>`` elements, their ``<pose>`` elements composed
parent to child, and the model poses of the world's ``<state>`` (which Gazebo writes when it
saves a world) in place of the models' own. A model is taken as an obstacle when it is static:
``<static>true</static>`` on it or on a model it is nested in, or every one of its links
``<kinematic>true</kinematic>``. A model that is neither is refused (it would move in Gazebo,
and a world of boxes cannot), with one error naming every such model.

Collision geometry: ``<box>``, ``<cylinder>`` and ``<sphere>``; ``<plane>`` (ground planes) is
ignored. Any other geometry (``<mesh>``, ``<heightmap>``, ``<capsule>``, ...), and every
``<include>`` but Gazebo's built-in ``model://ground_plane`` and ``model://sun``, is one error
naming all of them: included models are never looked up on disk.

The world model holds only upright boxes (:mod:`sim_bridge.worlds.floorplan`), so each collision
becomes the box of its footprint, standing on the floor, of kind ``"box"``, ``"cylinder"`` or
``"sphere"``: a box exactly; an upright cylinder as the square around its circle (its corners
reach ``r * sqrt(2)`` from the axis), one lying on its side as its rectangle; a sphere as the
square around the circle it cuts in the robot's height band. A shape turned so that none of
its axes is vertical is refused. The exact shapes, in the SDF frame, are kept in
``meta["sdf_shapes"]``. Only shapes reaching into the band from the floor to
:data:`ROBOT_HEIGHT` count; the others are counted in ``meta["ignored"]``.

The plan is the shapes' bounding box grown by :data:`MARGIN_M` of free floor and closed by a
wall of :data:`WALL_THICKNESS_M` (its far sides grown further to whole 0.05 m lattice cells),
so the outside is solid for the lidar and for collision alike.
pew-nav's world frame puts the plan's lower-left corner at (0, 0); ``meta["sdf_origin"]`` is
where that corner lies in the SDF world frame, and :func:`sim_bridge.worlds.ros_map.map_from_world`
converts as for a ROS map, so pictures, ``describe`` and ``pew-nav sim --start/--goal`` use
the SDF file's own coordinates.

The file is data: a regular file of at most :data:`MAX_SDF_BYTES`, no DOCTYPE or entity
declarations (refused before parsing, so no entity expansion can happen), at most
:data:`MAX_MODELS` models, :data:`MAX_LINKS` links, :data:`MAX_COLLISIONS` collisions, nesting
at most :data:`MAX_DEPTH` models deep and a plan at most :data:`MAX_PLAN_M` on a side.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pew_runtime.cli.files import UserFileError, read_user_bytes
from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.worlds.floorplan import Box, World
from sim_bridge.worlds.geometry import COLORS, LATTICE, WALL_HEIGHT

SDF_SUFFIXES = (".world", ".sdf")
SDF_VERSIONS = ("1.6", "1.7", "1.8", "1.9", "1.10")
MAX_SDF_BYTES = 16 << 20
MAX_MODELS = 10_000
MAX_LINKS = 20_000
MAX_COLLISIONS = 50_000
MAX_DEPTH = 32
MAX_PLAN_M = 1000.0
# The robot's height band: its highest sensor, the camera, sees up to its own mount height and
# the lidar sweeps below it; anything above neither collides with the robot nor is seen level.
ROBOT_HEIGHT = max(DEFAULT_SPEC.camera.mount_height, DEFAULT_SPEC.lidar.mount_height)
MARGIN_M = 1.0
WALL_THICKNESS_M = 0.1
# A shape counts as upright (or lying flat) when its axis is within this of vertical
# (horizontal): poses written with 1.5708 for pi/2 are 4e-6 rad off.
AXIS_TOLERANCE_RAD = math.radians(0.5)
BUILTIN_INCLUDES = ("model://ground_plane", "model://sun")


class SdfWorldError(ValueError):
    """An SDF file that cannot become a world; the message names the file and the element."""


@dataclass(frozen=True)
class _Shape:
    name: str
    shape: str  # box, cylinder, sphere
    pose: np.ndarray  # 4x4 in the SDF world frame
    size: tuple[float, ...]  # box (x, y, z), cylinder (radius, length), sphere (radius,)


def _bool(text: str | None) -> bool:
    return (text or "").strip().lower() in ("1", "true")


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _quat_rot(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 0:
        raise ValueError("a zero quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class _Reader:
    def __init__(self, path: Path, band_top: float) -> None:
        self.path = path
        self.band_top = band_top
        self.shapes: list[_Shape] = []
        self.unresolved: list[str] = []
        self.dynamic: list[str] = []
        self.counts = {"models": 0, "links": 0, "collisions": 0}
        self.planes = 0

    def fail(self, message: str) -> SdfWorldError:
        return SdfWorldError(f"SDF world {self.path}: {message}")

    def count(self, what: str, limit: int) -> None:
        self.counts[what] += 1
        if self.counts[what] > limit:
            raise self.fail(f"more than {limit} {what} (the most a world may have)")

    def numbers(self, el: ET.Element | None, n: int, where: str) -> list[float]:
        text = (el.text or "") if el is not None else ""
        try:
            values = [float(v) for v in text.split()]
        except ValueError:
            values = []
        if len(values) != n or not all(math.isfinite(v) for v in values):
            tag = el.tag if el is not None else "value"
            raise self.fail(f"{where}: <{tag}> must be {n} finite numbers, got {text.strip()!r}")
        return values

    def positive(self, parent: ET.Element, tag: str, where: str) -> float:
        (value,) = self.numbers(parent.find(tag), 1, where)
        if value <= 0:
            raise self.fail(f"{where}: <{tag}> must be > 0, got {value:g}")
        return value

    def pose(self, el: ET.Element, parent: str | None, where: str) -> np.ndarray:
        """The element's own ``<pose>`` as a 4x4 transform relative to its parent; a pose
        naming another frame is refused (``parent=None``: the frame it names is not checked)."""
        pose = el.find("pose")
        out = np.eye(4)
        if pose is None or not (pose.text or "").strip():
            return out
        frame = pose.get("relative_to", pose.get("frame", "")).strip()
        if parent is not None and frame and frame != parent:
            raise self.fail(
                f"{where}: <pose relative_to={frame!r}>: only poses relative to the parent "
                f"({parent!r}) are supported"
            )
        quat = pose.get("rotation_format", "euler_rpy").strip() == "quat_xyzw"
        values = self.numbers(pose, 7 if quat else 6, where)
        if quat:
            try:
                out[:3, :3] = _quat_rot(*values[3:])
            except ValueError as exc:
                raise self.fail(f"{where}: <pose>: {exc}") from None
        else:
            angles = values[3:]
            if _bool(pose.get("degrees")):
                angles = [math.radians(a) for a in angles]
            out[:3, :3] = _rot(*angles)
        out[:3, 3] = values[:3]
        return out

    def model(
        self,
        el: ET.Element,
        parent_pose: np.ndarray,
        parent: str,
        prefix: str,
        static: bool,
        state: dict[str, Any],
        depth: int,
    ) -> None:
        self.count("models", MAX_MODELS)
        if depth > MAX_DEPTH:
            raise self.fail(f"models nested more than {MAX_DEPTH} deep")
        name = el.get("name", "")
        where = f"model {prefix + name!r}"
        own = state.get(name, {})
        # A <state> pose is the model's pose in its parent's frame, as Gazebo saves it.
        pose = parent_pose @ (own["pose"] if "pose" in own else self.pose(el, parent, where))
        static = static or _bool(el.findtext("static"))
        links = el.findall("link")
        if not static and links and all(_bool(link.findtext("kinematic")) for link in links):
            static = True
        for inc in el.findall("include"):
            self.include(inc, f"{where}")
        for link in links:
            self.count("links", MAX_LINKS)
            lname = link.get("name", "")
            lwhere = f"{where} link {lname!r}"
            lpose = pose @ self.pose(link, name, lwhere)
            for col in link.findall("collision"):
                self.collision(col, lpose, lname, f"{prefix}{name}::{lname}", static)
        for child in el.findall("model"):
            self.model(
                child, pose, name, f"{prefix}{name}::", static, own.get("models", {}), depth + 1
            )

    def include(self, el: ET.Element, where: str) -> None:
        uri = (el.findtext("uri") or "").strip()
        if uri.rstrip("/") not in BUILTIN_INCLUDES:
            self.unresolved.append(f"<include> {uri or '(no uri)'} in {where}")

    def collision(
        self, el: ET.Element, link_pose: np.ndarray, link: str, owner: str, static: bool
    ) -> None:
        self.count("collisions", MAX_COLLISIONS)
        name = f"{owner}::{el.get('name', '')}"
        where = f"collision {name!r}"
        geometry = el.find("geometry")
        kids = list(geometry) if geometry is not None else []
        if not kids:
            raise self.fail(f"{where} has no <geometry>")
        geo = kids[0]
        if geo.tag == "plane":
            self.planes += 1
            return
        if geo.tag not in ("box", "cylinder", "sphere"):
            self.unresolved.append(f"<{geo.tag}> geometry in {where}")
            return
        if not static:
            model = owner.rsplit("::", 1)[0]
            if model not in self.dynamic:
                self.dynamic.append(model)
            return
        pose = link_pose @ self.pose(el, link, where)
        if geo.tag == "box":
            size = tuple(self.numbers(geo.find("size"), 3, where))
            if min(size) <= 0:
                raise self.fail(f"{where}: <size> must be > 0, got {size}")
        elif geo.tag == "cylinder":
            size = (self.positive(geo, "radius", where), self.positive(geo, "length", where))
        else:
            size = (self.positive(geo, "radius", where),)
        self.shapes.append(_Shape(name, geo.tag, pose, size))

    def footprint(self, s: _Shape) -> tuple[dict[str, Any], float, float] | None:
        """(exact shape record, z0, z1) with the footprint box's cx, cy, hx, hy, yaw filled in;
        None when nothing of it reaches into the height band."""
        rot, (x, y, z) = s.pose[:3, :3], s.pose[:3, 3]
        upright = math.cos(AXIS_TOLERANCE_RAD)
        flat = math.sin(AXIS_TOLERANCE_RAD)
        rec: dict[str, Any] = {"name": s.name, "shape": s.shape, "x": x, "y": y, "z": z}
        if s.shape == "box":
            vertical = [k for k in range(3) if abs(rot[2, k]) >= upright]
            if not vertical:
                raise self.fail(
                    f"collision {s.name!r}: a box with no vertical axis is not supported"
                )
            k = vertical[0]
            i, j = [a for a in range(3) if a != k]
            half = [v / 2 for v in s.size]
            z0, z1 = z - half[k], z + half[k]
            hx, hy, yaw = half[i], half[j], math.atan2(rot[1, i], rot[0, i])
            rec["size"] = list(s.size)
        elif s.shape == "cylinder":
            r, length = s.size
            axis = rot[:, 2]
            rec.update(radius=r, length=length)
            if abs(axis[2]) >= upright:
                z0, z1 = z - length / 2, z + length / 2
                hx = hy = r
                yaw = math.atan2(rot[1, 0], rot[0, 0])
                rec["axis"] = "vertical"
            elif abs(axis[2]) <= flat:
                z0, z1 = z - r, z + r
                hx, hy, yaw = length / 2, r, math.atan2(axis[1], axis[0])
                rec["axis"] = "horizontal"
            else:
                raise self.fail(
                    f"collision {s.name!r}: a cylinder neither upright nor lying flat is not "
                    "supported"
                )
        else:
            (r,) = s.size
            z0, z1 = z - r, z + r
            gap = max(0.0 - z, z - self.band_top, 0.0)  # centre to the band, vertically
            hx = hy = math.sqrt(max(r * r - gap * gap, 0.0))
            yaw = 0.0
            rec["radius"] = r
        if z1 <= 0.0 or z0 >= self.band_top or hx <= 0 or hy <= 0:
            return None
        rec.update(z0=z0, z1=z1, yaw=yaw, footprint=[x, y, hx, hy, yaw])
        return rec, z0, z1


def _state_poses(reader: _Reader, world: ET.Element) -> dict[str, Any]:
    """``<state><model name=...><pose>`` as {name: {"pose": 4x4, "models": {...}}}."""

    def walk(el: ET.Element, where: str, depth: int) -> dict[str, Any]:
        if depth > MAX_DEPTH:
            raise reader.fail(f"<state> models nested more than {MAX_DEPTH} deep")
        out: dict[str, Any] = {}
        for model in el.findall("model"):
            name = model.get("name", "")
            entry: dict[str, Any] = {"models": walk(model, f"{where}{name}::", depth + 1)}
            if (model.findtext("pose") or "").strip():
                # Gazebo saves a state pose in the parent's frame (and names no frame).
                entry["pose"] = reader.pose(model, None, f"<state> model {where + name!r}")
            out[name] = entry
        return out

    merged: dict[str, Any] = {}
    for state in world.findall("state"):
        merged.update(walk(state, "", 0))
    return merged


def parse_sdf_world(
    data: bytes, path: Path, band_top: float = ROBOT_HEIGHT, margin: float = MARGIN_M
) -> World:
    """An SDF world file's bytes as a World (see the module docstring for what is read)."""
    # Decoded here (not by the parser) so that the declaration check below sees the very text
    # that is parsed: a UTF-16 file could otherwise hide a DOCTYPE from a byte search.
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SdfWorldError(f"SDF world {path}: not UTF-8 text ({exc.reason})") from None
    if re.search(r"<!\s*(DOCTYPE|ENTITY)", text, re.IGNORECASE):
        raise SdfWorldError(
            f"SDF world {path}: DOCTYPE and entity declarations are not accepted (SDF uses none)"
        )
    text = re.sub(r"^\s*<\?xml[^>]*\?>", "", text)  # its encoding= is the bytes', not the str's
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise SdfWorldError(f"SDF world {path}: not well-formed XML: {exc}") from None
    reader = _Reader(path, band_top)
    if root.tag != "sdf":
        raise reader.fail(f"the root element is <{root.tag}>, not <sdf>")
    version = root.get("version", "").strip()
    if version not in SDF_VERSIONS:
        raise reader.fail(
            f"SDF version {version or '(none)'} is not supported (only {', '.join(SDF_VERSIONS)})"
        )
    worlds = root.findall("world")
    if len(worlds) != 1:
        raise reader.fail(f"expected one <world>, found {len(worlds)}")
    world_el = worlds[0]
    wname = world_el.get("name", "")
    state = _state_poses(reader, world_el)
    for inc in world_el.findall("include"):
        reader.include(inc, f"world {wname!r}")
    for model in world_el.findall("model"):
        reader.model(model, np.eye(4), "world", "", False, state, 0)
    if reader.unresolved:
        raise reader.fail(
            "cannot represent "
            + "; ".join(reader.unresolved)
            + " (only box, cylinder, sphere and plane collisions; includes are not looked up)"
        )
    if reader.dynamic:
        raise reader.fail(
            "models that are not static: "
            + ", ".join(repr(m) for m in reader.dynamic)
            + " (mark them <static>true</static> to have them as fixed obstacles)"
        )
    kept: list[dict[str, Any]] = []
    ignored = {"above_or_below_band": 0, "planes": reader.planes}
    for shape in reader.shapes:
        got = reader.footprint(shape)
        if got is None:
            ignored["above_or_below_band"] += 1
        else:
            kept.append(got[0])
    if not kept:
        raise reader.fail(
            f"no box, cylinder or sphere collision of a static model reaches into the robot's "
            f"height band (0 to {band_top:g} m)"
        )
    corners = np.concatenate(
        [
            Box(
                cx=r["x"], cy=r["y"], hx=r["footprint"][2], hy=r["footprint"][3], yaw=r["yaw"]
            ).corners()
            for r in kept
        ]
    )
    lo = corners.min(axis=0) - margin - WALL_THICKNESS_M
    hi = corners.max(axis=0) + margin + WALL_THICKNESS_M
    # Whole lattice cells, the far sides grown to fit: a grid at the lattice (or a divisor of
    # it) then has no strip of cells past the closing wall.
    width, height = (round(math.ceil(v / LATTICE - 1e-9) * LATTICE, 9) for v in hi - lo)
    if max(width, height) > MAX_PLAN_M:
        raise reader.fail(
            f"the obstacles span a {width:.0f} x {height:.0f} m plan, more than the "
            f"{MAX_PLAN_M:g} m a side allowed"
        )
    ox, oy = float(lo[0]), float(lo[1])
    boxes = [
        Box(
            cx=r["x"] - ox,
            cy=r["y"] - oy,
            hx=r["footprint"][2],
            hy=r["footprint"][3],
            yaw=r["yaw"],
            height=r["z1"],
            color=COLORS[r["shape"]],
            kind=r["shape"],
        )
        for r in kept
    ]
    t = WALL_THICKNESS_M / 2
    for cx, cy, hx, hy in (
        (width / 2, t, width / 2, t),
        (width / 2, height - t, width / 2, t),
        (t, height / 2, t, height / 2),
        (width - t, height / 2, t, height / 2),
    ):
        boxes.append(Box(cx, cy, hx, hy, height=WALL_HEIGHT, color=COLORS["wall"], kind="wall"))
    for rec in kept:  # JSON-friendly floats
        for key, value in rec.items():
            if isinstance(value, np.floating):
                rec[key] = float(value)
        rec["footprint"] = [float(v) for v in rec["footprint"]]
    return World(
        name=path.stem,  # Gazebo names most worlds "default": the file tells them apart
        seed=None,
        size_m=(width, height),
        boxes=tuple(boxes),
        meta={
            "source": "sdf",
            "path": str(path),
            "sha256": hashlib.sha256(data).hexdigest(),
            "sdf_version": version,
            "sdf_world_name": wname,
            "sdf_origin": [ox, oy, 0.0],
            "known_box": [0.0, 0.0, width, height],
            "band_top_m": band_top,
            "sdf_shapes": kept,
            "ignored": ignored,
        },
    )


def is_sdf_path(text: str | os.PathLike[str]) -> bool:
    return os.fspath(text).lower().endswith(SDF_SUFFIXES)


def load_sdf_world(path: str | os.PathLike[str], band_top: float = ROBOT_HEIGHT) -> World:
    """A Gazebo SDF world file as a World (see the module docstring)."""
    path = Path(path)
    try:
        data = read_user_bytes(path, MAX_SDF_BYTES)
    except UserFileError as exc:
        raise SdfWorldError(f"SDF world {path} {exc}") from None
    except OSError as exc:
        raise SdfWorldError(f"cannot read SDF world {path}: {exc.strerror or exc}") from exc
    return parse_sdf_world(data, path, band_top)

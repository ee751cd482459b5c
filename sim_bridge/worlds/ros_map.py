"""ROS ``map_server`` maps (YAML + PGM/PNG) as worlds of boxes, and the map frame.

Occupied cells become ``"wall"`` boxes and unknown cells ``"unknown"`` boxes, merged into
rectangles (:func:`merge_cells`). pew-nav's world frame puts the image's lower-left corner at
(0, 0); :func:`map_from_world` and :func:`world_from_map` convert to and from the map's own frame.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pew_runtime.cli.files import UserFileError, read_user_bytes, read_user_text
from sim_bridge.worlds.floorplan import Box, World
from sim_bridge.worlds.geometry import WALL_HEIGHT, Rect, box_from_rect

MAP_MODES = ("trinary", "scale")
# A map's image: 256 MiB holds a 16k x 16k PGM (800 m square at 5 cm cells).
MAX_MAP_IMAGE_BYTES = 256 << 20


def parse_map_yaml(text: str, path: Path) -> dict[str, Any]:
    """map_server's YAML, read with PyYAML (block or flow style, comments, booleans), and
    checked field by field: each problem is one line naming the file and the key."""
    import yaml  # the sim extra; only map loading needs it

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f":{where.line + 1}" if where is not None else ""
        raise ValueError(f"{path}{at}: not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a ROS map YAML must be a mapping, got {type(data).__name__}")
    missing = [k for k in ("image", "resolution", "origin") if k not in data]
    if missing:
        raise ValueError(f"{path}: ROS map YAML lacks {', '.join(missing)}")

    def number(key: str, default: float | None = None, *, positive: bool = False) -> float:
        value = data.get(key, default)
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if not ok or not math.isfinite(value) or (positive and value <= 0):
            kind = "a number > 0" if positive else "a number"
            raise ValueError(f"{path}: {key} must be {kind}, got {value!r}")
        return float(value)

    if not isinstance(data["image"], str) or not data["image"]:
        raise ValueError(f"{path}: image must be a file name, got {data['image']!r}")
    origin = data["origin"]
    if (
        not isinstance(origin, list)
        or len(origin) not in (2, 3)
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in origin)
        or not all(math.isfinite(v) for v in origin)
    ):
        raise ValueError(f"{path}: origin must be [x, y] or [x, y, yaw] numbers, got {origin!r}")
    negate = data.get("negate", 0)
    if negate not in (0, 1) or not isinstance(negate, int | bool):  # True == 1, False == 0
        raise ValueError(f"{path}: negate must be 0, 1, true or false, got {negate!r}")
    mode = data.get("mode", "trinary")
    if mode not in MAP_MODES:
        why = (
            " ('raw' maps hold occupancy values, not grey levels; convert them with map_server's "
            "map_saver in trinary mode)"
            if mode == "raw"
            else ""
        )
        raise ValueError(f"{path}: mode must be one of {', '.join(MAP_MODES)}, got {mode!r}{why}")
    out = {
        "image": data["image"],
        "resolution": number("resolution", positive=True),
        "origin": [float(v) for v in origin] + [0.0] * (3 - len(origin)),
        "negate": bool(negate),
        "occupied_thresh": number("occupied_thresh", 0.65),
        "free_thresh": number("free_thresh", 0.196),
        "mode": mode,
    }
    if not 0 <= out["free_thresh"] < out["occupied_thresh"] <= 1:
        raise ValueError(
            f"{path}: need 0 <= free_thresh < occupied_thresh <= 1, got "
            f"{out['free_thresh']} and {out['occupied_thresh']}"
        )
    return out


def _read_pgm(path: Path) -> np.ndarray:
    """A P5 (binary) or P2 (ASCII) PGM as floats in [0, 1], row 0 at the top."""
    data = read_user_bytes(path, MAX_MAP_IMAGE_BYTES)
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise ValueError(f"{path}: not a PGM (magic {magic!r})")
    tokens: list[int] = []
    pos = 2
    while len(tokens) < 3:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos)
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        tokens.append(int(data[pos:end]))
        pos = end
    width, height, maxval = tokens
    if magic == b"P5":
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        pixels = np.frombuffer(data, dtype=dtype, count=width * height, offset=pos + 1)
    else:
        pixels = np.array(data[pos:].split()[: width * height], dtype=np.int64)
    if pixels.size != width * height:
        raise ValueError(f"{path}: expected {width * height} pixels, found {pixels.size}")
    return pixels.reshape(height, width).astype(np.float64) / maxval


def _read_image(path: Path) -> np.ndarray:
    """Grey levels in [0, 1], row 0 at the top; colour images are averaged like map_server."""
    if path.suffix.lower() == ".pgm":
        return _read_pgm(path)
    from PIL import Image

    with Image.open(io.BytesIO(read_user_bytes(path, MAX_MAP_IMAGE_BYTES))) as image:
        rgb = np.asarray(image.convert("RGB"), dtype=np.float64)
    return rgb.mean(axis=2) / 255.0


def _row_runs(row: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], row.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, ends, strict=True))


def merge_cells(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover a boolean mask with disjoint rectangles ``(r0, r1, c0, c1)`` (ends exclusive).

    Runs of set cells in each row are stacked while the next row has the very same run, which
    turns walls and blocks into a few long boxes instead of one box per cell.
    """
    rects = []
    open_runs: dict[tuple[int, int], int] = {}
    for r in range(mask.shape[0] + 1):
        runs = _row_runs(mask[r]) if r < mask.shape[0] else []
        current = set(runs)
        for run in [k for k in open_runs if k not in current]:
            rects.append((open_runs.pop(run), r, *run))
        for run in runs:
            open_runs.setdefault(run, r)
    return sorted(rects)


def _boxes_from_mask(mask: np.ndarray, res: float, kind: str) -> list[Box]:
    return [
        box_from_rect(Rect(c0 * res, r0 * res, c1 * res, r1 * res), kind, WALL_HEIGHT)
        for r0, r1, c0, c1 in merge_cells(mask)
    ]


def load_ros_map(yaml_path: str | os.PathLike[str]) -> World:
    """A ROS ``map_server`` map (YAML + PGM/PNG) as a World of boxes.

    Occupied cells become ``"wall"`` boxes, unknown cells ``"unknown"`` boxes (the robot must
    not plan through them either), merged into rectangles. Inside pew-nav the world frame puts
    the image's lower-left corner at (0, 0), as for every generated world; the map's own frame
    is that turned by the origin's yaw and moved to the origin (:func:`map_from_world` and
    :func:`world_from_map` convert, ``describe`` reports it, the pictures are drawn in it and
    ``pew-nav sim`` takes ``--start``/``--goal`` in it), so a pose read off RViz on the robot's
    map means the same place here.

    Modes: ``trinary`` (the default): a cell is occupied above ``occupied_thresh``, free below
    ``free_thresh``, unknown between. ``scale``: map_server publishes the cells between the
    thresholds as graded occupancy (1..99) instead of unknown; a world of boxes has no grades,
    so here they stay unknown (not driven through), and occupied and free are as in trinary.
    ``raw`` (occupancy values stored as pixels) is refused with the reason.
    """
    path = Path(yaml_path)
    try:
        text = read_user_text(path)
    except UserFileError as exc:
        raise ValueError(f"ROS map {path} {exc}") from None
    except OSError as exc:
        raise ValueError(f"cannot read ROS map {path}: {exc.strerror}") from exc
    cfg = parse_map_yaml(text, path)
    res = cfg["resolution"]
    origin = cfg["origin"]
    image_path = Path(cfg["image"])
    if not image_path.is_absolute():
        image_path = path.parent / image_path
    try:
        grey = _read_image(image_path)
    except UserFileError as exc:
        raise ValueError(f"{path}: its image {image_path} {exc}") from None
    except OSError as exc:
        raise ValueError(
            f"{path}: cannot read its image {image_path}: {exc.strerror or exc}"
        ) from exc
    negate = cfg["negate"]
    occupied_thresh, free_thresh = cfg["occupied_thresh"], cfg["free_thresh"]
    p_occupied = grey if negate else 1.0 - grey
    image_occupied = p_occupied > occupied_thresh
    image_unknown = ~image_occupied & ~(p_occupied < free_thresh)
    occupied, unknown = image_occupied[::-1], image_unknown[::-1]  # image row 0 is the top
    if unknown.all():
        raise ValueError(f"{path}: the map has no known cell (every pixel is unknown)")
    world = world_from_masks(occupied, unknown, res, path.stem)
    world.meta.update(
        {
            "source": "ros_map",
            "yaml": str(path),
            "image": str(image_path),
            "resolution": res,
            "ros_origin": origin,
            "negate": negate,
            "mode": cfg["mode"],
            "occupied_thresh": occupied_thresh,
            "free_thresh": free_thresh,
        }
    )
    return world


def world_from_masks(occupied: np.ndarray, unknown: np.ndarray, res: float, name: str) -> World:
    """A World of merged boxes from (occupied, unknown) masks with row 0 at the bottom.

    ``meta["known_box"]`` is the known cells' bounding box, world frame ``[x0, y0, x1, y1]``:
    maps are mostly unknown border, which pictures leave out."""
    rows, cols = occupied.shape
    known = np.argwhere(~unknown)
    if len(known) == 0:
        raise ValueError(f"{name}: the map has no known cell (every pixel is unknown)")
    (r0, c0), (r1, c1) = known.min(axis=0), known.max(axis=0) + 1
    boxes = _boxes_from_mask(occupied, res, "wall") + _boxes_from_mask(unknown, res, "unknown")
    return World(
        name=name,
        seed=None,
        size_m=(round(cols * res, 9), round(rows * res, 9)),
        boxes=tuple(boxes),
        meta={"known_box": [round(float(v) * res, 9) for v in (c0, r0, c1, r1)]},
    )


def save_ros_map(
    occupied: np.ndarray, unknown: np.ndarray, res: float, yaml_path: str | os.PathLike[str]
) -> Path:
    """Write masks (row 0 at the bottom) as a map_server map: a binary PGM (0 occupied, 254
    free, 205 unknown, as map_saver writes) beside a trinary YAML with origin (0, 0, 0);
    ``load_ros_map`` reads it back into ``world_from_masks``' world. Returns the YAML path."""
    path = Path(yaml_path)
    if occupied.shape != unknown.shape:
        raise ValueError(f"mask shapes differ: {occupied.shape} vs {unknown.shape}")
    grey = np.full(occupied.shape, 254, dtype=np.uint8)
    grey[unknown] = 205
    grey[occupied] = 0
    image = path.with_suffix(".pgm")
    rows, cols = grey.shape
    image.write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + grey[::-1].tobytes())
    path.write_text(
        f"image: {image.name}\nresolution: {res}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    return path


# World sources that come with a frame of their own, and the meta key of its origin.
FRAME_ORIGIN_KEYS = {"ros_map": "ros_origin", "sdf": "sdf_origin"}


def has_map_frame(world: World) -> bool:
    """Whether the world was read from a file with its own frame (a ROS map, an SDF world)."""
    return world.meta.get("source") in FRAME_ORIGIN_KEYS


def map_origin(world: World) -> tuple[float, float, float]:
    """(x, y, yaw) of the world frame's (0, 0) in the map frame (a ROS map's or an SDF
    world's own); zeros for a generated world."""
    key = FRAME_ORIGIN_KEYS.get(world.meta.get("source", ""))
    if key is None:
        return (0.0, 0.0, 0.0)
    x, y, yaw = world.meta[key]
    return (float(x), float(y), float(yaw))


def map_from_world(world: World, pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """(..., 2) points or (..., 3) poses from pew-nav's world frame to the map's frame."""
    ox, oy, oyaw = map_origin(world)
    p = np.array(pose, dtype=np.float64)
    c, s = math.cos(oyaw), math.sin(oyaw)
    x, y = p[..., 0].copy(), p[..., 1].copy()
    p[..., 0], p[..., 1] = ox + c * x - s * y, oy + s * x + c * y
    if p.shape[-1] >= 3:
        p[..., 2] = (p[..., 2] + oyaw + math.pi) % (2 * math.pi) - math.pi
    return p


def world_from_map(world: World, pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """The inverse of :func:`map_from_world`: map-frame points or poses to the world frame."""
    ox, oy, oyaw = map_origin(world)
    p = np.array(pose, dtype=np.float64)
    c, s = math.cos(oyaw), math.sin(oyaw)
    dx, dy = p[..., 0] - ox, p[..., 1] - oy
    p[..., 0], p[..., 1] = c * dx + s * dy, -s * dx + c * dy
    if p.shape[-1] >= 3:
        p[..., 2] = (p[..., 2] - oyaw + math.pi) % (2 * math.pi) - math.pi
    return p

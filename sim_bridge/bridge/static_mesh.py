"""A world's boxes as a few static triangle meshes, with the faces no one can see left out.

As box multibodies a scanned map (sim_bridge.worlds.scanned_map: ~1,200 cell boxes, walls turned
into 5 cm staircases) is ten 128-link multibodies, and a physics step, a lidar scan and a camera
image there cost pybullet many times what they cost in a generated home of ~30 boxes
(benchmarks/bench_sim_geometry.py; docs/results.md, "pybullet's world geometry: boxes or
meshes"). One concave mesh per colour is a single static body with a bounding-volume tree, and a
side face that another box touches from outside is skipped (most faces of a staircase are), so
the TinyRenderer camera draws fewer triangles too. The geometry is the boxes': every visible face
is there, at the same place, with its box's colour and an outward normal for the shading.

Only boxes with ``yaw == 0`` hide each other's faces (every scanned-map box is axis aligned);
a turned box keeps all of its faces. A face is hidden only by a box at least as tall as its own,
so no strip above a lower neighbour goes missing. Boxes stand on the floor: no bottom faces.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim_bridge.worlds.floorplan import Box

# Coordinates closer than this are the same plane: scanned-map boxes are built as centre and
# half extent from a 5 cm lattice, so two touching faces can differ by a few ulps.
_TOL = 1e-6
# pybullet copies a mesh through its shared-memory command buffer; staying well below its
# vertex limit keeps every mesh of a large map in one call each.
MAX_VERTICES_PER_MESH = 32768


@dataclass(frozen=True)
class Mesh:
    """Triangles of one colour: ``indices`` (3 per triangle) into ``vertices`` and ``normals``."""

    vertices: np.ndarray  # (V, 3) float64, world frame
    normals: np.ndarray  # (V, 3) unit outward normal of each vertex's face
    indices: np.ndarray  # (3T,) int32, counter-clockwise seen from outside
    color: tuple[float, float, float]

    @property
    def triangles(self) -> int:
        return self.indices.size // 3


def _visible_pieces(lo: float, hi: float, covers: list[tuple[float, float]]) -> list[tuple]:
    """Parts of [lo, hi] that no interval in ``covers`` overlaps (pieces under _TOL dropped)."""
    pieces = []
    start = lo
    for c0, c1 in sorted(covers):
        if c0 > start + _TOL:
            pieces.append((start, min(c0, hi)))
        start = max(start, c1)
        if start >= hi - _TOL:
            break
    if hi - start > _TOL:
        pieces.append((start, hi))
    return pieces


def _aligned_side_pieces(boxes: Sequence[Box]) -> dict[int, list[tuple[str, float, float, float]]]:
    """For each axis-aligned box, its visible side pieces ``(side, plane, a0, a1)``.

    ``side`` is ``+x``, ``-x``, ``+y`` or ``-y``; ``plane`` is the face's x (or y) and
    ``[a0, a1]`` the visible span along the other axis.
    """
    aligned = [i for i, b in enumerate(boxes) if b.yaw == 0.0]
    if not aligned:
        return {}
    b = [boxes[i] for i in aligned]
    x0 = np.array([q.cx - q.hx for q in b])
    x1 = np.array([q.cx + q.hx for q in b])
    y0 = np.array([q.cy - q.hy for q in b])
    y1 = np.array([q.cy + q.hy for q in b])
    h = np.array([q.height for q in b])
    tall = h[None, :] >= h[:, None] - _TOL  # [i, j]: j can hide i's faces
    sides = {
        # side: (face plane of each box, does j fill the space just outside i's face, span)
        "+x": (x1, (x0[None, :] <= x1[:, None] + _TOL) & (x1[None, :] > x1[:, None] + _TOL)),
        "-x": (x0, (x1[None, :] >= x0[:, None] - _TOL) & (x0[None, :] < x0[:, None] - _TOL)),
        "+y": (y1, (y0[None, :] <= y1[:, None] + _TOL) & (y1[None, :] > y1[:, None] + _TOL)),
        "-y": (y0, (y1[None, :] >= y0[:, None] - _TOL) & (y0[None, :] < y0[:, None] - _TOL)),
    }
    out: dict[int, list[tuple[str, float, float, float]]] = {i: [] for i in aligned}
    for side, (plane, beyond) in sides.items():
        lo, hi = (y0, y1) if side[1] == "x" else (x0, x1)
        overlap = (lo[None, :] < hi[:, None] - _TOL) & (hi[None, :] > lo[:, None] + _TOL)
        hides = beyond & overlap & tall
        for k, i in enumerate(aligned):
            covers = [(float(lo[j]), float(hi[j])) for j in np.flatnonzero(hides[k])]
            for a0, a1 in _visible_pieces(float(lo[k]), float(hi[k]), covers):
                out[i].append((side, float(plane[k]), a0, a1))
    return out


_NORMALS = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0), "+y": (0.0, 1.0), "-y": (0.0, -1.0)}


def _side_quad(side: str, plane: float, a0: float, a1: float, height: float) -> np.ndarray:
    """(4, 3) corners of a vertical face, counter-clockwise seen from outside."""
    nx, ny = _NORMALS[side]
    # Walking the bottom edge with the outside on the right of "up" keeps the winding outward.
    if side[1] == "x":
        ends = [(plane, a0), (plane, a1)] if nx > 0 else [(plane, a1), (plane, a0)]
    else:
        ends = [(a1, plane), (a0, plane)] if ny > 0 else [(a0, plane), (a1, plane)]
    (xa, ya), (xb, yb) = ends
    return np.array([[xa, ya, 0.0], [xb, yb, 0.0], [xb, yb, height], [xa, ya, height]])


def _box_quads(box: Box, pieces: list[tuple[str, float, float, float]] | None) -> list:
    """(corners (4, 3), normal (3,)) of the box's visible faces; all four sides if no pieces."""
    corners = box.corners()  # counter-clockwise, seen from above
    quads = []
    if pieces is None:
        for k in range(4):
            (xa, ya), (xb, yb) = corners[k], corners[(k + 1) % 4]
            quad = np.array(
                [[xa, ya, 0.0], [xb, yb, 0.0], [xb, yb, box.height], [xa, ya, box.height]]
            )
            edge = np.array([xb - xa, yb - ya])
            normal = np.array([edge[1], -edge[0], 0.0]) / np.linalg.norm(edge)
            quads.append((quad, normal))
    else:
        for side, plane, a0, a1 in pieces:
            nx, ny = _NORMALS[side]
            quads.append((_side_quad(side, plane, a0, a1, box.height), np.array([nx, ny, 0.0])))
    top = np.column_stack([corners, np.full(4, box.height)])
    quads.append((top, np.array([0.0, 0.0, 1.0])))
    return quads


def _pack(quads: list, color: tuple[float, float, float]) -> Mesh:
    vertices = np.concatenate([q for q, _ in quads])
    normals = np.repeat(np.stack([n for _, n in quads]), 4, axis=0)
    base = 4 * np.arange(len(quads), dtype=np.int32)[:, None]
    indices = (base + np.array([0, 1, 2, 0, 2, 3], dtype=np.int32)).ravel()
    return Mesh(vertices, normals, indices, color)


def box_meshes(boxes: Sequence[Box], *, cull: bool = True) -> list[Mesh]:
    """The boxes' visible faces as meshes, one or more per colour (each under the vertex cap).

    ``cull=False`` keeps every face (what the box bodies had), for comparison.
    """
    pieces = _aligned_side_pieces(boxes) if cull else {}
    by_color: dict[tuple[float, float, float], list] = {}
    for i, box in enumerate(boxes):
        by_color.setdefault(tuple(box.color), []).extend(_box_quads(box, pieces.get(i)))
    per_mesh = MAX_VERTICES_PER_MESH // 4
    return [
        _pack(quads[k : k + per_mesh], color)
        for color, quads in by_color.items()
        for k in range(0, len(quads), per_mesh)
    ]

"""Boxes as culled meshes: every visible face kept, outward, and nothing a neighbour covers."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.bridge.static_mesh import MAX_VERTICES_PER_MESH, box_meshes
from sim_bridge.worlds.floorplan import Box
from sim_bridge.worlds.ros_map import world_from_masks

RES = 0.05
H = 2.5


def _triangles(meshes):
    """(T, 3, 3) corners and (T, 3) stored normals of every triangle."""
    tris, normals = [], []
    for m in meshes:
        idx = m.indices.reshape(-1, 3)
        tris.append(m.vertices[idx])
        normals.append(m.normals[idx[:, 0]])
    return np.concatenate(tris), np.concatenate(normals)


def _side_area(meshes) -> float:
    tris, normals = _triangles(meshes)
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    side = np.abs(normals[:, 2]) < 0.5
    return float(0.5 * np.linalg.norm(cross[side], axis=1).sum())


def _cell_world(mask: np.ndarray):
    return world_from_masks(mask, np.zeros_like(mask), RES, "cells")


def test_windings_face_outward_and_match_the_stored_normals() -> None:
    rng = np.random.default_rng(0)
    mask = rng.random((30, 40)) < 0.3
    boxes = [*_cell_world(mask).boxes, Box(3.0, 3.0, 0.4, 0.2, yaw=0.7, height=0.8)]
    tris, normals = _triangles(box_meshes(boxes))
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    unit = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    np.testing.assert_allclose(unit, normals, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_side_faces_left_are_exactly_the_outline_of_the_union(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random((25, 35)) < 0.35
    meshes = box_meshes(_cell_world(mask).boxes)
    padded = np.pad(mask, 1)
    # Each set cell's edge to an empty cell (or outside) is one RES-long strip of wall.
    edges = sum(
        int(np.sum(padded & ~np.roll(padded, shift, axis))) for axis in (0, 1) for shift in (1, -1)
    )
    assert _side_area(meshes) == pytest.approx(edges * RES * H, rel=1e-9)
    assert _side_area(box_meshes(_cell_world(mask).boxes, cull=False)) > _side_area(meshes)


def test_touching_boxes_hide_their_shared_face_but_not_a_taller_neighbours() -> None:
    low = Box(0.5, 0.5, 0.5, 0.5, height=1.0)
    tall = Box(1.5, 0.5, 0.5, 0.5, height=2.0)
    meshes = box_meshes([low, tall])
    # low's +x face is hidden by tall; tall's -x face stays: low covers only its lower half,
    # and a face is cut only by neighbours at least as tall (the strip above must show).
    expected = (3 * 1.0 * 1.0) + (4 * 1.0 * 2.0)
    assert _side_area(meshes) == pytest.approx(expected)


def test_a_partly_covered_face_keeps_the_uncovered_span() -> None:
    wide = Box(1.0, 0.5, 1.0, 0.5, height=H)  # x 0..2, y 0..1
    stub = Box(0.75, 1.25, 0.25, 0.25, height=H)  # x 0.5..1, y 1..1.5, on wide's +y face
    meshes = box_meshes([wide, stub])
    # Perimeter of the union: 2 + 1 + 2 + 1 + 2 * 0.5 (the stub's two sides), less nothing else.
    assert _side_area(meshes) == pytest.approx((2 + 1 + 2 + 1 + 2 * 0.5) * H)


def test_a_turned_box_keeps_all_its_faces_and_its_footprint() -> None:
    box = Box(2.0, 1.0, 0.4, 0.2, yaw=0.5, height=0.8)
    (mesh,) = box_meshes([box])
    assert mesh.triangles == 10  # four sides and a top, no bottom
    # Its top is the turned footprint itself.
    top = mesh.vertices[mesh.normals[:, 2] > 0.5]
    np.testing.assert_allclose(top[:, :2], box.corners(), atol=1e-12)
    assert _side_area([mesh]) == pytest.approx(2 * (0.8 + 0.4) * 0.8)


def test_colours_stay_apart_and_big_maps_split_under_the_vertex_cap() -> None:
    grey, red = (0.5, 0.5, 0.5), (0.9, 0.1, 0.1)
    boxes = [
        Box(0.2 * i, 0.0, 0.05, 0.05, yaw=0.1, color=grey if i % 2 else red) for i in range(4000)
    ]
    meshes = box_meshes(boxes)
    assert {m.color for m in meshes} == {grey, red}
    assert all(len(m.vertices) <= MAX_VERTICES_PER_MESH for m in meshes)
    assert len(meshes) > 2
    assert sum(m.triangles for m in meshes) == 4000 * 10

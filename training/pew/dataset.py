"""On-disk PEW data set: compressed shards plus a manifest, and an in-memory loader.

A shard is one ``.npz`` holding ``rgb`` (n, H, W, 3) uint8, ``occupancy`` bit-packed views
(n, N*N/8) uint8, ``labels`` (n, 9, 5) float32, ``poses`` (n, 3) and ``world_seed`` (n,).
``manifest.json`` records the spec, the generating config and every finished shard, and is
rewritten after each shard, so an interrupted generation resumes where it stopped.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pew_runtime.contract.spec import Spec

MANIFEST = "manifest.json"


def pack_views(views: np.ndarray) -> np.ndarray:
    return np.packbits(views.reshape(len(views), -1).astype(bool), axis=1)


def unpack_views(packed: np.ndarray, cells: int) -> np.ndarray:
    flat = np.unpackbits(packed, axis=1, count=cells * cells)
    return flat.reshape(len(packed), cells, cells)


def write_shard(path: Path, **arrays: np.ndarray) -> None:
    """Write atomically: a half-written shard never looks finished."""
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def read_manifest(root: Path) -> dict[str, Any]:
    path = Path(root) / MANIFEST
    if not path.exists():
        raise FileNotFoundError(
            f"no PEW data set at {root} (missing {MANIFEST}); run 'pew-nav train pew-data' first"
        )
    return json.loads(path.read_text())


def write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    path = Path(root) / MANIFEST
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    os.replace(tmp, path)


@dataclass
class PewArrays:
    """One split, in memory. Occupancy stays bit-packed until a batch is drawn."""

    rgb: np.ndarray
    occupancy_packed: np.ndarray
    labels: np.ndarray
    poses: np.ndarray
    world_seed: np.ndarray
    cells: int

    def __len__(self) -> int:
        return len(self.labels)

    def occupancy(self, index: np.ndarray) -> np.ndarray:
        return unpack_views(self.occupancy_packed[index], self.cells)


def load_split(root: Path, split: str, limit: int | None = None) -> PewArrays:
    """Load every finished shard of ``split`` ("train" or "val")."""
    root = Path(root)
    manifest = read_manifest(root)
    spec = Spec.from_dict(manifest["spec"])
    shards = [s for s in manifest["shards"] if s["split"] == split]
    if not shards:
        raise ValueError(f"PEW data set at {root} has no finished '{split}' shards")
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("rgb", "occupancy", "labels", "poses", "world_seed")
    }
    total = 0
    for shard in shards:
        with np.load(root / shard["file"]) as data:
            for key in parts:
                parts[key].append(data[key])
        total += shard["count"]
        if limit is not None and total >= limit:
            break
    cat = {k: np.concatenate(v)[:limit] for k, v in parts.items()}
    return PewArrays(
        cat["rgb"],
        cat["occupancy"],
        cat["labels"],
        cat["poses"],
        cat["world_seed"],
        spec.occupancy.cells,
    )


def flip_left_right(
    rgb: np.ndarray, views: np.ndarray, labels: np.ndarray, grid_y: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mirror a batch about the robot's x axis: image columns, view's y axis, subgoal columns
    (y -> -y) and angles (th -> pi - th). Doubles the data for free; needs a grid symmetric in y.
    """
    n_y = len(grid_y)
    rgb = rgb[:, :, ::-1]
    views = views[:, :, ::-1]
    lab = labels.reshape(len(labels), -1, n_y, 5)[:, :, ::-1].reshape(labels.shape).copy()
    ang = lab[..., 3:]
    lab[..., 3:] = np.where(ang > 0, np.pi - ang, 0.0)
    # A blocked subgoal stays all-zero; an axis at exactly 0 stays 0.
    return rgb, views, lab

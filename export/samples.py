"""Inputs for parity checks and int8 calibration: random ones and "real" ones.

Random inputs probe the whole graph, including values no robot produces (observations drawn
1.5x beyond their normalised range, noise images, coin-flip occupancy views).

Real inputs are what the deployed model will see. With a PEW data set (``--data``), its
held-out split (topped up from synthetic rooms when it is smaller than asked). Without one (and
for the policies, whose rollouts do not exist yet), they come from plausible synthetic rooms: a
rectangular room with box and cylinder furniture, a lidar scan cast analytically from a free
robot pose (with range noise, no-return beams past ``range_max`` and a few NaN dropouts), a
column-rendered RGB image of the same room from the camera's viewpoint, and every observation
vector built with ``pew_runtime.contract.observation`` from that scan, exactly as the runtime
builds it.
PEW values fed to the HL policies are the ground-truth labels of that room
(``training.pew.labels``), a realistic distribution of what a trained PEW model outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from pew_runtime.contract.models import TensorSpec
from pew_runtime.contract.observation import (
    hl_observation,
    ll_observation,
    occupancy_view,
    policy_beams,
)
from pew_runtime.contract.spec import Spec
from training.pew.labels import pew_labels

WALL_HEIGHT_M = 2.5


@dataclass
class Room:
    width: float
    depth: float
    boxes: np.ndarray  # (K, 4) xmin, ymin, xmax, ymax
    box_height: np.ndarray  # (K,)
    circles: np.ndarray  # (M, 3) cx, cy, r
    circle_height: np.ndarray  # (M,)
    colours: np.ndarray  # (K + M, 3) uint8, boxes first
    wall_colour: np.ndarray
    floor_colour: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator) -> Room:
        w, d = rng.uniform(3.0, 9.0, size=2)
        k, m = rng.integers(0, 5, size=2)
        lo = rng.uniform([0, 0], [w - 0.5, d - 0.5], size=(k, 2))
        boxes = np.column_stack([lo, lo + rng.uniform(0.3, 1.2, size=(k, 2))])
        circles = np.column_stack(
            [rng.uniform([0, 0], [w, d], size=(m, 2)), rng.uniform(0.1, 0.35, size=m)]
        )
        return cls(
            w,
            d,
            boxes,
            rng.uniform(0.4, 1.0, size=k),
            circles,
            rng.uniform(0.4, 1.2, size=m),
            rng.integers(30, 230, size=(k + m, 3)).astype(np.uint8),
            rng.integers(150, 240, size=3).astype(np.uint8),
            rng.integers(60, 160, size=3).astype(np.uint8),
        )

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Distance (M,) from points (M, 2) to the nearest wall or obstacle (< 0 inside)."""
        x, y = xy[:, 0], xy[:, 1]
        dist = np.minimum.reduce([x, y, self.width - x, self.depth - y])
        for xmin, ymin, xmax, ymax in self.boxes:
            dx = np.maximum.reduce([xmin - x, np.zeros_like(x), x - xmax])
            dy = np.maximum.reduce([ymin - y, np.zeros_like(y), y - ymax])
            inside = (dx == 0) & (dy == 0)
            dist = np.minimum(dist, np.where(inside, -1.0, np.hypot(dx, dy)))
        for cx, cy, r in self.circles:
            dist = np.minimum(dist, np.hypot(x - cx, y - cy) - r)
        return dist

    def cast(
        self, origins: np.ndarray, angles: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays (M, R) from origins (M, 2): distance to the first hit, the index of the obstacle
        hit (-1 for a wall), and the distance to the walls alone (the camera's background)."""
        ox, oy = origins[:, 0:1], origins[:, 1:2]
        dx, dy = np.cos(angles), np.sin(angles)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(dx > 0, (self.width - ox) / dx, np.where(dx < 0, -ox / dx, np.inf))
            ty = np.where(dy > 0, (self.depth - oy) / dy, np.where(dy < 0, -oy / dy, np.inf))
            wall = np.maximum(np.minimum(tx, ty), 0.0)
            best, index = wall.copy(), np.full(wall.shape, -1)
            for k, (xmin, ymin, xmax, ymax) in enumerate(self.boxes):
                t1x, t2x = (xmin - ox) / dx, (xmax - ox) / dx
                t1y, t2y = (ymin - oy) / dy, (ymax - oy) / dy
                near = np.maximum(np.minimum(t1x, t2x), np.minimum(t1y, t2y))
                far = np.minimum(np.maximum(t1x, t2x), np.maximum(t1y, t2y))
                t = np.where((far >= near) & (far > 0), np.maximum(near, 0.0), np.inf)
                t = np.nan_to_num(t, nan=np.inf)
                index = np.where(t < best, k, index)
                best = np.minimum(best, t)
            for m, (cx, cy, r) in enumerate(self.circles):
                fx, fy = ox - cx, oy - cy
                b = fx * dx + fy * dy
                disc = b * b - (fx * fx + fy * fy - r * r)
                root = np.sqrt(np.maximum(disc, 0.0))
                t0, t1 = -b - root, -b + root
                t = np.where(disc >= 0, np.where(t0 > 0, t0, np.where(t1 > 0, 0.0, np.inf)), np.inf)
                index = np.where(t < best, len(self.boxes) + m, index)
                best = np.minimum(best, t)
        return best, index, wall

    def heights(self) -> np.ndarray:
        return np.concatenate([self.box_height, self.circle_height])


def lidar_scan(room: Room, poses: np.ndarray, spec: Spec, rng: np.random.Generator) -> np.ndarray:
    """(M, 3) poses -> (M, beams) float32 ranges as a real lidar reports them."""
    lidar = spec.lidar
    rel = lidar.angle_min + np.arange(lidar.beams) * lidar.angle_increment
    dist, _, _ = room.cast(poses[:, :2], poses[:, 2:3] + rel[None, :])
    dist = dist + rng.normal(0.0, 0.01, size=dist.shape)
    dist = np.where(dist > lidar.range_max, np.inf, dist)  # no return
    dist[rng.random(dist.shape) < 0.01] = np.nan  # dropouts
    return dist.astype(np.float32)


def render_rgb(room: Room, pose: np.ndarray, spec: Spec, rng: np.random.Generator) -> np.ndarray:
    """Column renderer: per image column one ray; walls and furniture as vertical prisms."""
    cam = spec.camera
    h, w = cam.height, cam.width
    focal = (w / 2) / math.tan(math.radians(cam.hfov_deg) / 2)
    col = np.arange(w) + 0.5
    rel = np.arctan2(w / 2 - col, focal)  # image column 0 looks left (+y)
    dist, index, wall = room.cast(pose[None, :2], pose[2] + rel[None, :])
    dist, index, wall = dist[0], index[0], wall[0]
    depth_wall = np.maximum(wall * np.cos(rel), 0.05)
    depth_obj = np.maximum(dist * np.cos(rel), 0.05)
    rows = (np.arange(h) + 0.5 - h / 2)[:, None]  # down is positive
    img = np.empty((h, w, 3), np.float32)
    wall_top = h / 2 - focal * (WALL_HEIGHT_M - cam.mount_height) / depth_wall
    wall_bottom = h / 2 + focal * cam.mount_height / depth_wall
    img[:] = np.array([200.0, 200.0, 205.0])  # ceiling
    shade = np.clip(1.2 - depth_wall / 12.0, 0.4, 1.0)[None, :, None]
    is_wall = (rows + h / 2 >= wall_top[None, :]) & (rows + h / 2 < wall_bottom[None, :])
    img = np.where(is_wall[..., None], room.wall_colour * shade, img)
    img = np.where((rows + h / 2 >= wall_bottom[None, :])[..., None], room.floor_colour, img)
    has_obj = index >= 0
    if has_obj.any():
        heights = room.heights()[np.maximum(index, 0)]
        top = h / 2 - focal * (heights - cam.mount_height) / depth_obj
        bottom = h / 2 + focal * cam.mount_height / depth_obj
        is_obj = has_obj[None, :] & (rows + h / 2 >= top) & (rows + h / 2 < bottom)
        colour = room.colours[np.maximum(index, 0)].astype(np.float32)
        obj_shade = np.clip(1.2 - depth_obj / 10.0, 0.4, 1.0)[:, None]
        img = np.where(is_obj[..., None], (colour * obj_shade)[None, :, :], img)
    img += rng.normal(0.0, 4.0, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class Scenes:
    """n plausible robot situations; every array's first axis is the sample."""

    ranges: np.ndarray  # (n, beams) float32, raw as a lidar reports (inf, NaN included)
    rgb: np.ndarray  # (n, H, W, 3) uint8
    occupancy: np.ndarray  # (n, N, N) uint8, from the runtime's occupancy_view
    pew: np.ndarray  # (n, n_grid, 5) float32 ground-truth PEW values
    goal_polar: np.ndarray  # (n, 2) distance m, bearing rad of a goal in the room
    subgoal_polar: np.ndarray  # (n, 2) of a nearby subgoal
    wheel_speeds: np.ndarray  # (n, 2) rad/s


@lru_cache(maxsize=8)  # every role of one export run draws from the same rooms
def plausible_scenes(spec: Spec, n: int, seed: int = 0) -> Scenes:
    """``n`` situations from ``seed``; cached, so treat the arrays as read-only."""
    rng = np.random.default_rng(seed)
    ranges, rgb, pew, goal = [], [], [], []
    for _ in range(n):
        room = Room.random(rng)
        for _attempt in range(100):  # a free pose with the robot's body clear of everything
            pose = np.array([rng.uniform(0, room.width), rng.uniform(0, room.depth), 0.0])
            if room.clearance(pose[None, :2])[0] > spec.robot.body_radius + 0.05:
                break
        pose[2] = rng.uniform(-math.pi, math.pi)
        ranges.append(lidar_scan(room, pose[None], spec, rng)[0])
        rgb.append(render_rgb(room, pose, spec, rng))

        def cast(p: np.ndarray, room: Room = room) -> np.ndarray:
            return lidar_scan(room, p, spec, rng)

        def blocked(xy: np.ndarray, room: Room = room) -> np.ndarray:
            return room.clearance(xy) <= 0.0

        pew.append(pew_labels(pose[None], cast, blocked, spec)[0])
        target = rng.uniform([0, 0], [room.width, room.depth]) - pose[:2]
        local = math.atan2(target[1], target[0]) - pose[2]
        goal.append([math.hypot(*target), (local + math.pi) % (2 * math.pi) - math.pi])
    ranges_arr = np.stack(ranges)
    max_w = spec.robot.max_wheel_speed
    return Scenes(
        ranges=ranges_arr,
        rgb=np.stack(rgb),
        occupancy=occupancy_view(ranges_arr, spec.lidar, spec.occupancy),
        pew=np.stack(pew).astype(np.float32),
        goal_polar=np.asarray(goal, np.float32),
        subgoal_polar=np.column_stack(
            [rng.uniform(0.05, 2.2, n), rng.uniform(-math.pi, math.pi, n)]
        ).astype(np.float32),
        wheel_speeds=rng.uniform(-max_w, max_w, size=(n, 2)).astype(np.float32),
    )


def real_inputs(
    role: str,
    spec: Spec,
    n: int,
    inputs: list[TensorSpec],
    *,
    seed: int = 1,
    data: Path | None = None,
    offset: int = 0,
) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """(inputs by name, PEW labels or None) for ``n`` realistic samples of a role's model.

    ``seed`` picks the synthetic rooms; with a data set, ``offset`` skips its first samples
    instead (so calibration and evaluation sets do not overlap).
    """
    if role in ("pew", "rgb-features") and data is not None:
        inputs_, labels = pew_dataset_inputs(role, spec, n, Path(data), offset)
        short = n - len(next(iter(inputs_.values())))
        if short <= 0:
            return inputs_, labels
        # A small held-out split still gets n checks: top up from synthetic rooms.
        extra, extra_labels = real_inputs(role, spec, short, inputs, seed=seed)
        merged = {k: np.concatenate([v, extra[k]]) for k, v in inputs_.items()}
        both = None if labels is None else np.concatenate([labels, extra_labels])
        return merged, both
    scenes = plausible_scenes(spec, n, seed)
    if role == "pew":
        return {"rgb": scenes.rgb, "occupancy": scenes.occupancy}, scenes.pew
    if role == "rgb-features":
        return {"rgb": scenes.rgb}, None
    if role == "ll":
        obs = ll_observation(scenes.ranges, scenes.subgoal_polar, scenes.wheel_speeds, spec)
    elif role == "ddpg-flat":  # the flat baseline steers to the final goal instead
        obs = ll_observation(scenes.ranges, scenes.goal_polar, scenes.wheel_speeds, spec)
    elif role == "hl":
        obs = hl_observation(scenes.ranges, scenes.goal_polar, scenes.pew, spec)
    elif role in ("hl-lidar", "ddqn-discrete"):
        obs = np.concatenate([policy_beams(scenes.ranges, spec.lidar), scenes.goal_polar], -1)
    elif role == "hl-lidar-rgb":
        # No PEW checkpoint is tied to this one: half-normal stand-ins for ReLU-then-pooled
        # ResNet features, at the width the network takes.
        n_feat = int(inputs[0].shape[1]) - spec.lidar.policy_beams - 2
        feat = np.abs(np.random.default_rng(seed).normal(0.0, 0.5, size=(n, n_feat)))
        beams = policy_beams(scenes.ranges, spec.lidar)
        obs = np.concatenate([beams, scenes.goal_polar, feat.astype(np.float32)], -1)
    else:
        raise ValueError(f"no real inputs for role {role!r}")
    return {"obs": obs.astype(np.float32)}, None


def pew_dataset_inputs(
    role: str, spec: Spec, n: int, data: Path, offset: int = 0
) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Held-out samples ``offset .. offset + n`` of a PEW data set made for the same spec
    (fewer, possibly none, when the split is smaller)."""
    from training.pew.dataset import load_split, read_manifest

    data_spec = Spec.from_dict(read_manifest(data)["spec"])
    diffs = spec.differences(data_spec)
    if diffs:
        raise ValueError(f"PEW data set {data} was made for another spec: {'; '.join(diffs)}")
    split = load_split(data, "val", limit=offset + n)
    index = np.arange(min(offset, len(split)), len(split))
    if role == "rgb-features":
        return {"rgb": split.rgb[index]}, None
    return {"rgb": split.rgb[index], "occupancy": split.occupancy(index)}, split.labels[index]


def random_inputs(
    inputs: list[TensorSpec], n: int, *, seed: int = 0, obs_scale: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Random inputs of the graph's concrete shapes (batch ``n``)."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for t in inputs:
        shape = (n, *(int(d) for d in t.shape[1:]))
        if t.name == "occupancy":
            out[t.name] = rng.integers(0, 2, size=shape, dtype=np.uint8)
        elif t.dtype == "uint8":
            out[t.name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            x = rng.uniform(-1.5, 1.5, size=shape)
            if obs_scale is not None:  # the network multiplies by scale; undo it
                x = x / obs_scale
            out[t.name] = x.astype(np.float32)
    return out


def batches(inputs: dict[str, np.ndarray], size: int) -> list[dict[str, np.ndarray]]:
    n = len(next(iter(inputs.values())))
    return [{k: v[i : i + size] for k, v in inputs.items()} for i in range(0, n, size)]

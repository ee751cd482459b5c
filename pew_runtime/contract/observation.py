"""Observation code shared by training, PEW labels and the onboard runtime (numpy only).

Everything a policy or the PEW model sees is computed here, once, and imported by training and
by the runtime, so the robot cannot behave differently on board than in training
(train/deploy skew is designed out, and tested).

Frames: robot frame x forward, y left; a pose is ``(x, y, yaw)`` in the world/odom frame.
Occupancy view: ``view[i, j]`` with ``i`` along the robot's x axis (forward grows with ``i``) and
``j`` along its y axis (left grows with ``j``); cell centres sit at
``((i + 0.5 - N/2) * res, (j + 0.5 - N/2) * res)``, so the robot is at the view's centre.
``1`` marks free cells, ``0`` occupied or unknown.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from pew_runtime.contract.spec import LidarSpec, OccupancySpec, Spec


class ObservationError(ValueError):
    """Input that cannot be turned into an observation (wrong shape, wrong size)."""


def clean_ranges(ranges: np.ndarray, lidar: LidarSpec) -> np.ndarray:
    """NaN, +inf and readings beyond ``range_max`` mean "no return": treat them as ``range_max``.

    Readings below ``range_min`` are kept at ``range_min``: the obstacle is closer than the
    sensor can resolve, which is the last thing a policy should mistake for free space. That
    includes ``-inf``, which REP 117 defines as "detection too close to quantify".
    """
    r = np.asarray(ranges, dtype=np.float32)
    if r.shape[-1] != lidar.beams:
        raise ObservationError(f"scan has {r.shape[-1]} beams, spec expects {lidar.beams}")
    r = np.where(np.isnan(r) | (r == np.inf), np.float32(lidar.range_max), r)
    return np.clip(r, lidar.range_min, lidar.range_max)  # -inf -> range_min


def policy_beams(ranges: np.ndarray, lidar: LidarSpec, *, cleaned: bool = False) -> np.ndarray:
    """Full scan (..., beams) -> min-pooled, normalised beams (..., policy_beams) in [0, 1].

    Min-pooling keeps the nearest obstacle in each sector, so thin obstacles never vanish.
    ``cleaned``: ``ranges`` already went through :func:`clean_ranges` (the runtime's LL tick
    cleans once for its contact check and its observation).
    """
    r = ranges if cleaned else clean_ranges(ranges, lidar)
    group = lidar.beams // lidar.policy_beams
    pooled = r.reshape(*r.shape[:-1], lidar.policy_beams, group).min(axis=-1)
    return (pooled / np.float32(lidar.range_max)).astype(np.float32)


@lru_cache(maxsize=8)
def _view_geometry(lidar: LidarSpec, occ: OccupancySpec) -> tuple[np.ndarray, np.ndarray]:
    """Per cell of the view: the beam that passes through its centre and its radius."""
    n, res = occ.cells, occ.resolution
    centres = (np.arange(n) + 0.5 - n / 2) * res
    x, y = np.meshgrid(centres, centres, indexing="ij")
    radius = np.hypot(x, y).astype(np.float32)
    angle = np.arctan2(y, x)
    beam = np.floor((angle - lidar.angle_min) / lidar.angle_increment + 0.5).astype(np.int64)
    in_fov = (beam >= 0) & (beam < lidar.beams)
    if lidar.fov_deg >= 360.0:
        beam %= lidar.beams
        in_fov[:] = True
    # Cells outside a narrower field of view get an index that can never be free.
    beam = np.where(in_fov, beam, lidar.beams)
    return beam, radius


def occupancy_view(ranges: np.ndarray, lidar: LidarSpec, occ: OccupancySpec) -> np.ndarray:
    """Scan (..., beams) -> robot-centred view (..., N, N) uint8, 1 = free (paper eq. 4).

    A cell is free when it lies along a beam closer than that beam's hit; everything else
    (behind a hit, outside the field of view) is occupied or unknown. A beam with no return is
    free out to ``range_max``.
    """
    r = clean_ranges(ranges, lidar)
    beam, radius = _view_geometry(lidar, occ)
    # A sentinel beam of range 0 makes cells outside the field of view never free.
    padded = np.concatenate([r, np.zeros((*r.shape[:-1], 1), dtype=np.float32)], axis=-1)
    return (radius < padded[..., beam]).astype(np.uint8)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi). A float gives a float (Python's ``%`` is numpy's for floats: the
    same result, without numpy's per-call cost, for the per-tick controllers)."""
    if isinstance(angle, float):
        return (angle + math.pi) % (2 * math.pi) - math.pi
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def to_robot_frame(pose: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """World points (..., 2) -> robot-frame points for a pose ``(x, y, yaw)``."""
    pose = np.asarray(pose, dtype=np.float64)
    d = np.asarray(points_xy, dtype=np.float64) - pose[..., None, :2]
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def to_world_frame(pose: np.ndarray, points_local: np.ndarray) -> np.ndarray:
    """Robot-frame points (..., 2) -> world points for a pose ``(x, y, yaw)``."""
    pose = np.asarray(pose, dtype=np.float64)
    p = np.asarray(points_local, dtype=np.float64)
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    x = c * p[..., 0] - s * p[..., 1] + pose[..., None, 0]
    y = s * p[..., 0] + c * p[..., 1] + pose[..., None, 1]
    return np.stack([x, y], axis=-1)


def polar(pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """Target in world frame -> ``(distance m, bearing rad in [-pi, pi))`` in the robot frame."""
    local = to_robot_frame(np.asarray(pose), np.asarray(target_xy)[..., None, :])[..., 0, :]
    dist = np.hypot(local[..., 0], local[..., 1])
    bearing = np.arctan2(local[..., 1], local[..., 0])
    return np.stack([dist, bearing], axis=-1).astype(np.float32)


def polar_point(pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """:func:`polar` for one pose and one target, in scalar math: the same values (to float32
    rounding) at a fraction of the calls, for the runtime's per-scan LL tick."""
    x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
    dx, dy = float(target_xy[0]) - x, float(target_xy[1]) - y
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return np.array((math.hypot(lx, ly), math.atan2(ly, lx)), dtype=np.float32)


def grid_subgoals(spec: Spec) -> np.ndarray:
    """(n_grid, 2) grid subgoal positions in the robot frame, action order."""
    return np.asarray(spec.subgoals.grid_points(), dtype=np.float64)


def rotation_angles(spec: Spec) -> np.ndarray:
    """(n_rotations,) relative heading changes of the rotation actions, action order."""
    return np.asarray(spec.subgoals.rotation_angles(), dtype=np.float64)


def ll_observation(
    ranges: np.ndarray,
    subgoal_polar: np.ndarray,
    wheel_speeds: np.ndarray,
    spec: Spec,
    *,
    cleaned: bool = False,
) -> np.ndarray:
    """``[policy beams || subgoal (m, rad) || wheel speeds (rad/s)]`` (..., ll_obs_dim) float32.

    Physical units on purpose: the exported graph holds the normalisation, so the runtime
    never re-implements it. ``cleaned``: as for :func:`policy_beams`.
    """
    beams = policy_beams(ranges, spec.lidar, cleaned=cleaned)
    parts = [beams, np.asarray(subgoal_polar, np.float32), np.asarray(wheel_speeds, np.float32)]
    return np.concatenate(parts, axis=-1).astype(np.float32)


class LLObservationBuffer:
    """:func:`ll_observation` for one robot, written in place into one (1, ll_obs_dim) float32
    buffer with a handful of numpy calls: the runtime's per-scan LL tick.

    Bit-identical to ``ll_observation(clean_ranges(r), polar_point(pose, xy),
    body_to_wheels(v, w))`` (tested). Why it exists: the tick runs once per 100 ms, so every
    call into numpy finds its code cold, and the generic path's ~20 small array calls (clean,
    clip, pool, concatenate, casts, ``np.stack`` for two wheel speeds) cost several times
    their warm time. Sector minima come first, straight from the raw ranges: clamping is
    monotone, so the minimum of the cleaned beams of a sector is the clamped NaN-ignoring
    minimum of its raw beams (``fmin`` skips NaN; a sector of NaN only means no return, as
    NaN does in :func:`clean_ranges`). One instance per thread: the buffer is reused.
    """

    def __init__(self, spec: Spec) -> None:
        lidar = spec.lidar
        self._beams, self._policy = lidar.beams, lidar.policy_beams
        self._group = lidar.beams // lidar.policy_beams
        self._rmin, self._rmax = np.float32(lidar.range_min), np.float32(lidar.range_max)
        r, half = spec.robot.wheel_radius, spec.robot.wheel_separation / 2
        self._wheel_r, self._half = float(r), float(half)
        self.buffer = np.zeros((1, spec.ll_obs_dim), dtype=np.float32)
        self._row = self.buffer[0]
        self._sector = np.empty(self._policy, dtype=np.float32)

    def set_scan(self, ranges: np.ndarray) -> float:
        """Write the policy beams from a raw scan; returns the nearest cleaned range (m), the
        same as ``float(clean_ranges(ranges).min())``."""
        r = np.asarray(ranges, dtype=np.float32)
        if r.shape != (self._beams,):
            raise ObservationError(f"scan has shape {r.shape}, spec expects ({self._beams},)")
        g = self._sector
        np.fmin.reduce(r.reshape(self._policy, self._group), axis=1, out=g)
        np.fmin(g, self._rmax, out=g)  # NaN (a sector without return) and beyond -> range_max
        np.fmax(g, self._rmin, out=g)  # -inf and too close -> range_min
        np.divide(g, self._rmax, out=self._row[: self._policy])
        return float(g.min())

    def set_state(self, pose: tuple[float, float, float], target_xy: np.ndarray,
                  v: float, w: float) -> np.ndarray:  # fmt: skip
        """Write subgoal (polar, robot frame) and measured wheel speeds; returns the buffer."""
        x, y, yaw = pose
        dx, dy = float(target_xy[0]) - x, float(target_xy[1]) - y
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        row, p = self._row, self._policy
        # The same float64 maths as polar_point and body_to_wheels, then one float32 rounding.
        row[p] = math.hypot(lx, ly)
        row[p + 1] = math.atan2(ly, lx)
        row[p + 2] = (v - w * self._half) / self._wheel_r
        row[p + 3] = (v + w * self._half) / self._wheel_r
        return self.buffer


def hl_observation(
    ranges: np.ndarray, goal_polar: np.ndarray, pew_values: np.ndarray, spec: Spec
) -> np.ndarray:
    """``[policy beams || goal (m, rad) || flattened PEW (9x5)]`` (..., hl_obs_dim) float32."""
    beams = policy_beams(ranges, spec.lidar)
    pew = np.asarray(pew_values, np.float32)
    pew = pew.reshape(*pew.shape[:-2], -1) if pew.shape[-2:] == (spec.subgoals.n_grid, 5) else pew
    if pew.shape[-1] != spec.pew_dim:
        raise ObservationError(f"PEW values have {pew.shape[-1]} entries, expected {spec.pew_dim}")
    return np.concatenate([beams, np.asarray(goal_polar, np.float32), pew], axis=-1).astype(
        np.float32
    )


def hl_lidar_observation(ranges: np.ndarray, goal_polar: np.ndarray, spec: Spec) -> np.ndarray:
    """``[policy beams || goal (m, rad)]`` (..., policy_beams + 2) float32: the HL state of the
    Lidar + Target ablation (``hl-lidar``), which has no PEW input."""
    beams = policy_beams(ranges, spec.lidar)
    return np.concatenate([beams, np.asarray(goal_polar, np.float32)], axis=-1).astype(np.float32)

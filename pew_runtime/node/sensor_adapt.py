"""Adapt a robot's own lidar and camera to the spec's sensors, or say why they cannot be.

The policies were trained on one planar lidar (the spec's: ``beams`` beams from ``-fov/2``,
counter-clockwise, at the robot's centre) and one camera (``width`` x ``height`` rgb8). A
stock robot has something else: a TurtleBot3 LDS-01 scans 0..2pi in 360 beams, an RPLidar
~1,150 beams, a Hokuyo 270 degrees; cameras send bgr8 or rgba8 at 640x480. This module maps
them onto what the models expect, once per message, in the runtime's input path:

* :class:`ScanAdapter`: every beam of the robot's scan (angles from its own ``angle_min`` and
  ``angle_increment``, turned by the lidar's mount yaw, moved by its mount offset from
  ``base_link`` when there is one) goes to the spec beam nearest its direction; a spec beam
  takes the **nearest return** (min) over the beams that fall on it, so a thin obstacle never
  vanishes in the resampling. A spec beam the sensor does not look along is **no return**
  (``inf``, which the observation code reads as free to ``range_max``, as it reads any beam
  without a return); a spec beam between two beams of a sparser sensor takes the nearer
  neighbour's reading. Readings outside the sensor's own ``[range_min, range_max]`` are "no
  return" (drivers use 0 for it), except ``-inf``, "too close" (REP 117), which stays the
  nearest possible reading. A scan already in the spec's layout passes through untouched.
* :class:`ImageAdapter`: rgb8, bgr8, rgba8 or bgra8 at any size -> rgb8 at the spec's size:
  the centre is cropped to the spec's aspect ratio (a 640x480 image loses its sides, never
  squashes), then shrunk by averaging the source pixels over each target pixel (area
  resampling, which does not alias) or, for a smaller source, enlarged by nearest neighbour.
  Images without colour (mono8, 8UC1) or with an ambiguous channel order (8UC3, 8UC4), and
  empty images, are refused with the reason: the PEW model only knows RGB.

Plans (index arrays) are built once per sensor layout and cached (the :data:`MAX_PLANS` most
recently used layouts), so the per-message cost is a gather and a reduction
(``benchmarks/bench_sensor_adapt.py`` measures it). Building a plan costs up to beams x spec
beams (each spec beam no sensor beam falls on looks for its nearest one), so a scan whose
product exceeds :data:`MAX_PLAN_CELLS` is refused before anything is built: a peer sending huge
scans with a new layout every message gets a cheap refusal, not a plan per message.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass, replace
from typing import Generic, TypeVar

import numpy as np

from pew_runtime.contract.spec import CameraSpec, LidarSpec
from pew_runtime.wire.types import Image, Scan
from pew_runtime.wire.validate import MAX_FRAME_ID

_ANGLE_TOL = 1e-4  # rad, as messages.validate_scan: float32 wire fields and driver rounding
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
# Channel order that gives RGB, per encoding.
_TO_RGB = {"rgb8": (0, 1, 2), "bgr8": (2, 1, 0), "rgba8": (0, 1, 2), "bgra8": (2, 1, 0)}
_MAX_SCAN_BEAMS = 100_000  # a sane LaserScan; beyond it the plan itself would cost too much
# Sensor beams x spec beams a resampling plan may cost (360 spec beams: ~11,600 sensor beams,
# well above any 2D lidar's); the nearest-beam search runs in chunks of _PLAN_CHUNK cells.
MAX_PLAN_CELLS = 1 << 22
_PLAN_CHUNK = 1 << 18
MAX_PLANS = 16  # sensor layouts whose plans are kept (least recently used dropped first)


V = TypeVar("V")


class _Lru(Generic[V]):
    """A dict of at most ``size`` entries; the least recently used goes first (thread-safe)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: Hashable, value: V) -> V:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)
            return value

    def __len__(self) -> int:
        return len(self._items)


class AdaptError(ValueError):
    """A sensor message that cannot be brought to the spec's sensor (the reason says why)."""


@dataclass(frozen=True)
class Mount:
    """Where the lidar sits on ``base_link``: offset (m) and yaw (rad, counter-clockwise)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    @property
    def translated(self) -> bool:
        return self.x != 0.0 or self.y != 0.0


_CENTRE = Mount()  # the lidar at base_link's origin, facing forward: nothing to move


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _spec_beam(theta: np.ndarray, lidar: LidarSpec) -> tuple[np.ndarray, np.ndarray]:
    """The spec beam nearest each direction ``theta`` (rad, base_link), and which fall inside
    the spec's field of view (within half a beam of its first or last beam)."""
    inc = lidar.angle_increment
    # Offset from the spec's first beam, in [-inc/2, 2pi - inc/2), in beams.
    u = (_wrap(theta - lidar.angle_min + inc / 2.0 - math.pi) + math.pi) / inc - 0.5
    j = np.floor(u + 0.5).astype(np.int64)
    if lidar.fov_deg >= 360.0:
        j %= lidar.beams  # float fuzz at the seam
    return j, (j >= 0) & (j < lidar.beams)


class _ScanPlan:
    """Which sensor beams feed which spec beam, for one sensor layout without translation."""

    def __init__(self, n: int, angle_min: float, inc: float, lidar: LidarSpec, yaw: float):
        beams = lidar.beams
        theta = angle_min + yaw + inc * np.arange(n, dtype=np.float64)
        j, keep = _spec_beam(theta, lidar)
        pairs_bin, pairs_beam = [j[keep]], [np.nonzero(keep)[0]]
        # Spec beams no sensor beam fell on but which lie between two of them (a sparser
        # sensor) take the nearest one; beyond the sensor's arc they stay "no return".
        hit = np.zeros(beams, dtype=bool)
        hit[j[keep]] = True
        empty = np.nonzero(~hit)[0]
        rows = max(1, _PLAN_CHUNK // n)  # spec beams per chunk: memory stays bounded
        for lo in range(0, len(empty), rows):
            part = empty[lo : lo + rows]
            phi = lidar.angle_min + lidar.angle_increment * part
            diff = np.abs(_wrap(phi[:, None] - theta[None, :]))
            nearest = diff.argmin(axis=1)
            covered = diff[np.arange(len(part)), nearest] <= abs(inc) / 2.0 + 1e-9
            pairs_bin.append(part[covered])
            pairs_beam.append(nearest[covered])
        bins = np.concatenate(pairs_bin)
        src = np.concatenate(pairs_beam)
        order = np.argsort(bins, kind="stable")
        self.src = src[order].astype(np.intp)
        self.bins, self.starts = np.unique(bins[order], return_index=True)
        self.beams = beams
        self.looks = len(self.bins)  # spec beams the sensor covers

    def apply(self, ranges: np.ndarray) -> np.ndarray:
        out = np.full(self.beams, np.inf, dtype=np.float32)
        if len(self.src):
            out[self.bins] = np.minimum.reduceat(ranges[self.src], self.starts)
        return out


def _limits(scan: Scan) -> tuple[np.float32, np.float32]:
    """The scan's own valid range; a driver that states none (non-finite or empty) is trusted."""
    lo, hi = np.float32(scan.range_min), np.float32(scan.range_max)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        return np.float32(0.0), np.float32(np.inf)
    return lo, hi


class ScanAdapter:
    """``adapter(scan) -> scan in the spec's layout`` (the same object when it already is)."""

    def __init__(
        self,
        lidar: LidarSpec,
        mount: Mount = Mount(),
        mount_of: Callable[[str], Mount | None] | None = None,
        resample: bool = True,
    ) -> None:
        """``mount``: the lidar's mount from the config; when it is the default (centre,
        unturned), ``mount_of(scan.frame_id)`` gives it instead (the static TF ``base_link -> <scan
        frame>``; None while unknown, and such a scan is refused). ``resample`` false: another
        layout is passed on as it is (validation refuses it); readings are still brought to
        REP 117's terms."""
        self.lidar, self.mount, self._mount_of = lidar, mount, mount_of
        self.resample = resample
        self._angle_min = float(np.float32(lidar.angle_min))
        self._inc = float(np.float32(lidar.angle_increment))
        # Keyed by layout fields from the wire: bounded, least recently used dropped first.
        self._plans: _Lru[_ScanPlan] = _Lru(MAX_PLANS)
        self._trig: _Lru[tuple[np.ndarray, np.ndarray]] = _Lru(MAX_PLANS)

    @property
    def cached_plans(self) -> int:
        """Sensor layouts whose plans are cached (at most :data:`MAX_PLANS` of each kind)."""
        return len(self._plans) + len(self._trig)

    def mount_for(self, frame_id: str) -> Mount:
        """The lidar's mount for a scan in ``frame_id``; AdaptError while ``mount_of`` does not
        know it yet (the robot is not driven on a scan read in an unknown orientation)."""
        if self.mount != _CENTRE or self._mount_of is None:
            return self.mount
        if len(frame_id) > MAX_FRAME_ID:  # no frame is named so; never a cache key either
            raise AdaptError(
                f"scan frame_id of {len(frame_id)} characters (at most {MAX_FRAME_ID})"
            )
        mount = self._mount_of(frame_id)
        if mount is None:
            raise AdaptError(
                f"the lidar's mount is unknown: no tf_static to the scan's frame {frame_id!r} "
                "yet (publish it, e.g. robot_state_publisher, or set sensors.mount = "
                '"config" with sensors.lidar_x/y/yaw)'
            )
        return mount

    def matches(self, scan: Scan, mount: Mount | None = None) -> bool:
        """The scan is the spec's layout already (and the lidar sits at the centre, unturned)."""
        lidar = self.lidar
        return (
            len(scan.ranges) == lidar.beams
            and abs(scan.angle_min - lidar.angle_min) <= _ANGLE_TOL
            and abs(scan.angle_increment - lidar.angle_increment) <= _ANGLE_TOL / lidar.beams
            and (self.mount_for(scan.frame_id) if mount is None else mount) == _CENTRE
        )

    def __call__(self, scan: Scan) -> Scan:
        if len(scan.ranges) and np.isnan(np.asarray(scan.ranges, dtype=np.float32)).all():
            return scan  # measured nothing: validation refuses it as a dead sensor
        mount = self.mount_for(scan.frame_id)
        if self.matches(scan, mount) or not self.resample:
            return self.as_reported(scan)
        n = len(scan.ranges)
        inc, a0 = float(scan.angle_increment), float(scan.angle_min)
        if not 0 < n <= _MAX_SCAN_BEAMS:
            raise AdaptError(f"cannot adapt a scan of {n} beams")
        if n * self.lidar.beams > MAX_PLAN_CELLS:
            raise AdaptError(
                f"a scan of {n} beams would cost a resampling plan of {n} x "
                f"{self.lidar.beams} spec beams, more than {MAX_PLAN_CELLS:,} cells"
            )
        if not (math.isfinite(inc) and math.isfinite(a0)) or inc == 0.0:
            raise AdaptError(f"cannot adapt a scan with angle_increment {inc} from angle_min {a0}")
        if abs(inc) * (n - 1) > 2.0 * math.pi + 1e-3:
            raise AdaptError(f"scan of {n} beams of {inc:.6g} rad spans more than a full turn")
        if len(scan.intensities) not in (0, n):
            raise AdaptError(f"scan has {len(scan.intensities)} intensities for {n} ranges")
        ranges = self._sensor_ranges(scan)
        key = (n, a0, inc, mount)
        if mount.translated:
            out = self._project(ranges, key)
        else:
            plan = self._plans.get(key)
            if plan is None:
                plan = self._plans.put(key, _ScanPlan(n, a0, inc, self.lidar, mount.yaw))
            out = plan.apply(ranges)
        return Scan(
            stamp=scan.stamp,
            ranges=out,
            angle_min=self._angle_min,
            angle_increment=self._inc,
            range_min=float(np.float32(self.lidar.range_min)),
            range_max=float(np.float32(self.lidar.range_max)),
            frame_id=scan.frame_id,
            scan_time=scan.scan_time,
        )

    def as_reported(self, scan: Scan) -> Scan:
        """The scan in its own layout with its readings in REP 117's terms: a finite reading
        outside ``[range_min, range_max]``, or 0.0, is no return (+inf); NaN, +-inf and
        negative readings are kept (validation refuses a negative one). The same object when
        nothing changes."""
        r = np.asarray(scan.ranges, dtype=np.float32)
        lo, hi = _limits(scan)
        invalid = np.isfinite(r) & (r >= 0.0) & ((r == 0.0) | (r < lo) | (r > hi))
        if not invalid.any():
            return scan
        return replace(scan, ranges=np.where(invalid, np.float32(np.inf), r))

    def _sensor_ranges(self, scan: Scan) -> np.ndarray:
        """The sensor's readings with its own invalid ones as no return (+inf), -inf kept.

        Outside ``[range_min, range_max]`` is invalid (REP 117), and 0.0 is never a distance:
        drivers whose ``range_min`` is 0 (LDS-01/02) report an empty beam as 0.0."""
        r = np.asarray(scan.ranges, dtype=np.float32)
        lo, hi = _limits(scan)
        ok = (r >= lo) & (r <= hi) & (r != 0.0)  # NaN compares false: no return
        out = np.where(ok, r, np.float32(np.inf))
        out[r == -np.inf] = -np.inf  # "too close to measure" stays an obstacle
        return out

    def _project(self, ranges: np.ndarray, key: tuple[int, float, float, Mount]) -> np.ndarray:
        """A lidar mounted off the centre: each return as a point in base_link, then its
        direction and distance from the centre (only returns move; no return stays none)."""
        n, a0, inc, mount = key
        trig = self._trig.get(key)
        if trig is None:
            theta = a0 + mount.yaw + inc * np.arange(n, dtype=np.float64)
            trig = self._trig.put(key, (np.cos(theta), np.sin(theta)))
        cos, sin = trig
        lidar = self.lidar
        out = np.full(lidar.beams, np.inf, dtype=np.float32)
        # "Too close to measure" (-inf): an obstacle at the lidar itself.
        r = np.where(ranges == -np.inf, np.float32(0.0), ranges).astype(np.float64)
        hit = np.isfinite(r)
        px = mount.x + r[hit] * cos[hit]
        py = mount.y + r[hit] * sin[hit]
        j, keep = _spec_beam(np.arctan2(py, px), lidar)
        np.minimum.at(out, j[keep], np.hypot(px, py)[keep].astype(np.float32))
        return out


class _ImagePlan:
    """Crop box and resampling indices from one source size to the spec's."""

    def __init__(self, h: int, w: int, camera: CameraSpec) -> None:
        th, tw = camera.height, camera.width
        # Centre crop to the target aspect ratio (w/h), in whole pixels.
        if w * th > h * tw:  # too wide
            cw, ch = round(h * tw / th), h
        else:
            cw, ch = w, round(w * th / tw)
        cw, ch = max(1, min(w, cw)), max(1, min(h, ch))
        self.y0, self.x0 = (h - ch) // 2, (w - cw) // 2
        self.ch, self.cw = ch, cw
        self.rows = self._axis(ch, th)
        self.cols = self._axis(cw, tw)

    @staticmethod
    def _axis(src: int, dst: int) -> tuple[str, np.ndarray, np.ndarray | None]:
        if src == dst:
            return ("same", np.arange(dst), None)
        if src > dst:  # shrink: average each target pixel's span of source pixels
            edges = np.floor(np.arange(dst + 1) * src / dst + 1e-9).astype(np.intp)
            return ("area", edges[:-1], np.diff(edges).astype(np.float32))
        return ("nearest", np.floor((np.arange(dst) + 0.5) * src / dst).astype(np.intp), None)


def _resample(data: np.ndarray, axis: int, how: tuple[str, np.ndarray, np.ndarray | None]):
    kind, idx, counts = how
    if kind == "same":
        return data
    if kind == "nearest":
        return np.take(data, idx, axis=axis)
    summed = np.add.reduceat(data, idx, axis=axis, dtype=np.float32)
    shape = [1, 1, 1]
    shape[axis] = len(idx)
    return summed / counts.reshape(shape)


class ImageAdapter:
    """``adapter.rgb(image) -> (height, width, 3) uint8`` at the spec's size, RGB order."""

    def __init__(self, camera: CameraSpec) -> None:
        self.camera = camera
        self._plans: _Lru[_ImagePlan] = _Lru(8)  # keyed by sizes from the wire

    def problems(self, image: Image) -> list[str]:
        """Why this image cannot be adapted to the spec's camera; empty when it can."""
        if image.encoding not in COLOUR_ENCODINGS:
            why = (
                "has no colour"
                if image.encoding in ("mono8", "8UC1")
                else "has no defined channel order"
            )
            return [
                f"image encoding {image.encoding!r} {why}; the PEW model needs RGB "
                f"(one of {', '.join(COLOUR_ENCODINGS)})"
            ]
        if image.height == 0 or image.width == 0:
            return [f"image is empty ({image.width}x{image.height})"]
        return []

    def matches(self, image: Image) -> bool:
        cam = self.camera
        return image.encoding == "rgb8" and (image.height, image.width) == (cam.height, cam.width)

    def rgb(self, image: Image) -> np.ndarray:
        """The image as the PEW model's input; raises :class:`AdaptError` when it cannot be."""
        if self.matches(image):
            return np.ascontiguousarray(image.data)
        problems = self.problems(image)
        if problems:
            raise AdaptError(problems[0])
        h, w = image.height, image.width
        plan = self._plans.get((h, w))
        if plan is None:
            plan = self._plans.put((h, w), _ImagePlan(h, w, self.camera))
        data = image.data[plan.y0 : plan.y0 + plan.ch, plan.x0 : plan.x0 + plan.cw]
        out = _resample(_resample(data, 0, plan.rows), 1, plan.cols)
        # Channel order (and alpha dropped) on the small result: a gather at full size would
        # copy the whole source image.
        out = out[:, :, list(_TO_RGB[image.encoding])]
        if out.dtype != np.uint8:
            out = np.rint(out).astype(np.uint8)
        return np.ascontiguousarray(out)

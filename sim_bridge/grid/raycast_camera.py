"""The robot's forward camera, ray-cast over the floor plan's boxes, not rasterised by pybullet.

Training renders one image per HL decision for every env, and with pybullet's TinyRenderer
that image is the largest cost of a ``pew-hrl`` decision (docs/results.md, "The training
camera"). A world here is only boxes standing on a floor, seen by a level pinhole camera, so each
pixel's ray can be intersected with the boxes analytically: per image column the ray's 2D
footprint is slab-tested against every box once, and per row only the boxes that column crosses
are checked in height.

Shading is TinyRenderer's as pybullet configures it here (no shadows, a directional light
:data:`sim_bridge.worlds.rendering.LIGHT_DIRECTION`, ambient / diffuse / specular coefficients
:data:`sim_bridge.worlds.rendering.LIGHT_COEFFS`, flat colours): ``floor(c * (ambient + diffuse
* max(n.l, 0)
+ specular * max(r.z, 0) ** 2))`` with ``c = floor(255 * colour)`` and ``r`` the light reflected
about the face normal; nothing hit is white. The specular exponent was fitted to pybullet's own
images, and so was where a pixel is sampled (its lower-left corner).
``tests/test_raycast_camera.py`` holds this camera to pybullet's images of the same poses, pixel
by pixel and through the PEW model.

Poses are ``(x, y, yaw)`` of the robot's base frame, the camera at ``spec.camera.mount_height``
above the floor, looking along the robot's x axis, exactly as :meth:`PybulletSim.camera` mounts it.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from sim_bridge.worlds.floorplan import World
from sim_bridge.worlds.rendering import (
    CAMERA_NEAR_M,
    FLOOR_COLOR,
    LIGHT_COEFFS,
    LIGHT_DIRECTION,
    camera_far,
)

# Fitted, not a pybullet parameter: pybullet's top faces lit at n.l = 0.894 read 0.952 of their
# colour, ambient + diffuse give 0.913, and the rest is 0.05 * 0.894 ** 2 (val-00, 40 poses).
SPECULAR_EXPONENT = 2.0
_TOP = 4  # face index of a box's top; 0..3 are its +x, -x, +y, -y sides in the box frame
_FLOOR = -1
_NOTHING = -2


def _shade(base: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """uint8 colour of a face with unit ``normal`` (3,) and base colours ``base`` (..., 3)."""
    light = np.asarray(LIGHT_DIRECTION, dtype=np.float64)
    light /= np.linalg.norm(light)
    ambient, diffuse, specular = LIGHT_COEFFS
    n_dot_l = float(normal @ light)
    reflected_z = 2.0 * n_dot_l * normal[2] - light[2]
    factor = (
        ambient
        + diffuse * max(n_dot_l, 0.0)
        + specular * max(reflected_z, 0.0) ** SPECULAR_EXPONENT
    )
    c = np.floor(np.asarray(base, dtype=np.float64) * 255.0)
    return np.minimum(np.floor(c * factor), 255.0).astype(np.uint8)


def _box_arrays(world: World) -> tuple[np.ndarray, np.ndarray]:
    """(n, 7) float64 ``cx, cy, cos yaw, sin yaw, hx, hy, height`` and (n, 5, 3) uint8 face
    colours of the world's boxes."""
    geometry = np.empty((len(world.boxes), 7), dtype=np.float64)
    shades = np.empty((len(world.boxes), 5, 3), dtype=np.uint8)
    for k, b in enumerate(world.boxes):
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        geometry[k] = (b.cx, b.cy, c, s, b.hx, b.hy, b.height)
        # Side normals in the world frame: the box frame's +x, -x, +y, -y axes rotated by yaw.
        sides = ((c, s), (-c, -s), (-s, c), (s, -c))
        for f, (nx, ny) in enumerate(sides):
            shades[k, f] = _shade(np.asarray(b.color), np.array([nx, ny, 0.0]))
        shades[k, _TOP] = _shade(np.asarray(b.color), np.array([0.0, 0.0, 1.0]))
    return geometry, shades


class RaycastCamera:
    """Images of one world's forward camera at arbitrary poses, as pybullet would render them."""

    def __init__(self, world: World, spec: Spec = DEFAULT_SPEC) -> None:
        cam = spec.camera
        self.world, self.spec = world, spec
        self.geometry, self.shades = _box_arrays(world)
        self.floor = _shade(np.asarray(FLOOR_COLOR), np.array([0.0, 0.0, 1.0]))
        self.size = np.asarray(world.size_m, dtype=np.float64)
        self.tan_x = math.tan(math.radians(cam.hfov_deg) / 2.0)
        # pybullet's vertical field of view follows from the horizontal one and the aspect.
        self.tan_y = self.tan_x / (cam.width / cam.height)
        self.far = camera_far(world)

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        """(n, height, width, 3) uint8 rgb images for ``poses`` (n, 3)."""
        cam = self.spec.camera
        poses = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 3))
        out = np.empty((len(poses), cam.height, cam.width, 3), dtype=np.uint8)
        _render(
            self.geometry,
            self.shades,
            self.floor,
            self.size,
            poses,
            float(cam.mount_height),
            self.tan_x,
            self.tan_y,
            CAMERA_NEAR_M,
            self.far,
            out,
        )
        return out

    def image(self, pose: tuple[float, float, float]) -> np.ndarray:
        """(height, width, 3) uint8 image at one pose."""
        return self(np.asarray([pose]))[0]


@nb.njit(cache=True, inline="always")
def _slab(o, d, half, t0, t1, face, face_low, face_high):
    """``[t0, t1]`` clipped to the ray's stretch inside ``|o + t d| <= half``, and the face it
    enters through (``face_low`` at ``-half``, ``face_high`` at ``+half``) if that entry is the
    latest so far; an empty interval (t0 > t1) if the ray misses the slab."""
    if abs(d) < 1e-12:
        if abs(o) > half:
            return 1.0, 0.0, face
        return t0, t1, face
    ta, tb, fa = (-half - o) / d, (half - o) / d, face_low
    if ta > tb:
        ta, tb, fa = tb, ta, face_high
    if ta > t0:
        t0, face = ta, fa
    return t0, min(t1, tb), face


@nb.njit(cache=True)
def _render(geometry, shades, floor, size, poses, eye_z, tan_x, tan_y, near, far, out):
    n_boxes = geometry.shape[0]
    height, width = out.shape[1], out.shape[2]
    # Per column: the boxes its ray's footprint crosses, nearest entry first.
    hit = np.empty(n_boxes, dtype=np.int64)
    s_in = np.empty(n_boxes, dtype=np.float64)
    s_out = np.empty(n_boxes, dtype=np.float64)
    face = np.empty(n_boxes, dtype=np.int64)
    for p in range(poses.shape[0]):
        ex, ey, yaw = poses[p, 0], poses[p, 1], poses[p, 2]
        fx, fy = math.cos(yaw), math.sin(yaw)
        for j in range(width):
            # The ray is forward + a * right + b * up, so its parameter is the view depth, which
            # is what pybullet's near and far planes clip.
            # TinyRenderer samples each pixel at its lower-left corner (pixel centres matched
            # 98.5 % of pixels, corners all of them on test-c).
            a = (2.0 * j / width - 1.0) * tan_x
            dx, dy = fx + a * fy, fy - a * fx  # right = (sin yaw, -cos yaw)
            m = 0
            for k in range(n_boxes):
                cx, cy, c, s = geometry[k, 0], geometry[k, 1], geometry[k, 2], geometry[k, 3]
                hx, hy = geometry[k, 4], geometry[k, 5]
                ox = c * (ex - cx) + s * (ey - cy)
                oy = -s * (ex - cx) + c * (ey - cy)
                lx = c * dx + s * dy
                ly = -s * dx + c * dy
                # Faces: 0 / 1 are the box's +x / -x sides, 2 / 3 its +y / -y sides.
                t0, t1, f = _slab(ox, lx, hx, -1e30, 1e30, -1, 1, 0)
                t0, t1, f = _slab(oy, ly, hy, t0, t1, f, 3, 2)
                # A box the camera stands inside (t0 < 0) is skipped: no valid pose does that.
                if t0 > t1 or t0 < 0.0:
                    continue
                # Insertion into the column's list, ordered by entry.
                q = m
                while q > 0 and s_in[q - 1] > t0:
                    hit[q], s_in[q] = hit[q - 1], s_in[q - 1]
                    s_out[q], face[q] = s_out[q - 1], face[q - 1]
                    q -= 1
                hit[q], s_in[q], s_out[q], face[q] = k, t0, t1, f
                m += 1
            for i in range(height):
                b = (1.0 - 2.0 * (i + 1.0) / height) * tan_y  # row 0 is the top
                best, owner, which = far, _NOTHING, 0
                if b < 0.0:
                    sf = -eye_z / b
                    px, py = ex + sf * dx, ey + sf * dy
                    if near <= sf < best and 0.0 <= px <= size[0] and 0.0 <= py <= size[1]:
                        best, owner = sf, _FLOOR
                for q in range(m):
                    si = s_in[q]
                    if si >= best:
                        break  # every later box enters farther than what is already seen
                    k = hit[q]
                    top = geometry[k, 6]
                    z = eye_z + si * b
                    if 0.0 <= z <= top and si >= near:
                        best, owner, which = si, k, face[q]
                        break  # a side face at entry is this box's nearest point
                    if b < 0.0 and z > top:
                        st = (top - eye_z) / b
                        if near <= st <= s_out[q] and st < best:
                            best, owner, which = st, k, _TOP
                for ch in range(3):
                    if owner == _NOTHING:
                        out[p, i, j, ch] = 255
                    elif owner == _FLOOR:
                        out[p, i, j, ch] = floor[ch]
                    else:
                        out[p, i, j, ch] = shades[owner, which, ch]

"""What the HL state adds after ``[beams || goal polar]``, one provider per state configuration:

* ``pew``: the PEW model's 45 values from the rendered RGB image and the scan's occupancy view
  (the paper's method);
* ``pew-labels``: ground-truth PEW values (no render, no network; for fast experiments only);
* ``lidar``: nothing (the Lidar + Target ablation);
* ``lidar-rgb``: ResNet18 features of the RGB image, from the trained PEW model's encoder,
  global-average-pooled and frozen (no ImageNet weights can be fetched here).

The image is rendered from the same floor plan at the robot's pose, by default with
:mod:`sim_bridge.grid.raycast_camera` (``camera="raycast"``), which gives pybullet's TinyRenderer
images pixel for pixel at a few percent of its cost; ``camera="pybullet"`` renders with
TinyRenderer itself, exactly as the sim bridge does for the robot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from pew_runtime.contract.models import load_model
from pew_runtime.contract.observation import occupancy_view
from pew_runtime.contract.spec import Spec
from sim_bridge.bridge.pybullet_sim import PybulletSim
from sim_bridge.grid.raycast_camera import RaycastCamera
from training.nets.checkpoint import load_checkpoint
from training.nets.pew import PewNet, PewOnly, decode
from training.pew.labels import pew_labels
from training.worlds.nav_worlds import NavWorld

STATES = ("pew", "pew-labels", "lidar", "lidar-rgb")
CAMERAS = ("raycast", "pybullet")


class Perception(Protocol):
    dim: int

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray, scans: np.ndarray) -> np.ndarray:
        """(n, dim) float32 features for robots in ``worlds[world_idx]`` at ``poses``."""
        ...


class NoPerception:
    dim = 0

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray, scans: np.ndarray) -> np.ndarray:
        return np.zeros((len(poses), 0), dtype=np.float32)


class Renderer(Protocol):
    renders: int

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(n, height, width, 3) uint8 camera images of robots in ``worlds[world_idx]``."""
        ...

    def set_world(self, i: int, world: NavWorld) -> None:
        """World ``i`` is now ``world`` (a streamed env moved a slot to a fresh home)."""
        ...

    def close(self) -> None: ...


class PybulletRenderer:
    """One pybullet scene per world, used only to render the camera at arbitrary poses."""

    def __init__(self, worlds: list[NavWorld], spec: Spec) -> None:
        self.sims = [PybulletSim(w.world, spec) for w in worlds]
        self.spec = spec
        self.renders = 0

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray) -> np.ndarray:
        cam = self.spec.camera
        out = np.empty((len(poses), cam.height, cam.width, 3), dtype=np.uint8)
        for k, (w, pose) in enumerate(zip(world_idx, poses, strict=True)):
            sim = self.sims[int(w)]
            sim.reset(tuple(pose))
            out[k] = sim.camera()
        self.renders += len(poses)
        return out

    def set_world(self, i: int, world: NavWorld) -> None:
        self.sims[i].close()
        self.sims[i] = PybulletSim(world.world, self.spec)

    def close(self) -> None:
        for sim in self.sims:
            sim.close()


class RaycastRenderer:
    """The same images ray-cast from each world's boxes (:mod:`sim_bridge.grid.raycast_camera`):
    no pybullet scene to build when a streamed slot moves to a fresh home, and one numba call
    per world for all of its robots."""

    def __init__(self, worlds: list[NavWorld], spec: Spec) -> None:
        self.cameras = [RaycastCamera(w.world, spec) for w in worlds]
        self.spec = spec
        self.renders = 0

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray) -> np.ndarray:
        cam = self.spec.camera
        world_idx = np.asarray(world_idx)
        out = np.empty((len(poses), cam.height, cam.width, 3), dtype=np.uint8)
        for w in np.unique(world_idx):
            sel = np.flatnonzero(world_idx == w)
            out[sel] = self.cameras[int(w)](np.asarray(poses)[sel])
        self.renders += len(poses)
        return out

    def set_world(self, i: int, world: NavWorld) -> None:
        self.cameras[i] = RaycastCamera(world.world, self.spec)

    def close(self) -> None:
        pass  # nothing held but arrays


def make_renderer(camera: str, worlds: list[NavWorld], spec: Spec) -> Renderer:
    """The renderer named ``camera`` (one of :data:`CAMERAS`) for ``worlds``."""
    if camera == "raycast":
        return RaycastRenderer(worlds, spec)
    if camera == "pybullet":
        return PybulletRenderer(worlds, spec)
    raise ValueError(f"unknown camera {camera!r}: expected one of {', '.join(CAMERAS)}")


class _RenderedPerception:
    renderer: Renderer

    def set_world(self, i: int, world: NavWorld) -> None:
        self.renderer.set_world(i, world)


class PewModelPerception(_RenderedPerception):
    """The paper's HL input: PEW predicted from RGB + occupancy view."""

    def __init__(self, model: torch.nn.Module, renderer: Renderer, spec: Spec) -> None:
        self.model, self.renderer, self.spec = model.eval(), renderer, spec
        self.dim = spec.pew_dim

    @torch.no_grad()
    def __call__(self, world_idx: np.ndarray, poses: np.ndarray, scans: np.ndarray) -> np.ndarray:
        if not len(poses):
            return np.zeros((0, self.dim), dtype=np.float32)
        rgb = torch.from_numpy(self.renderer(world_idx, poses))
        views = torch.from_numpy(occupancy_view(scans, self.spec.lidar, self.spec.occupancy))
        return decode(self.model(rgb, views)).reshape(len(poses), -1).numpy()


class OnnxPerception(_RenderedPerception):
    """The same inputs from exported models through onnxruntime, as the robot runs them.

    ``role="pew"``: the PEW model (rgb + occupancy view -> 45 values); ``role="rgb-features"``:
    the PEW model's pooled ResNet trunk (rgb -> features) for the hl-lidar-rgb ablation.
    2.5-3.9x faster than torch eager here (2.2-2.5 vs 5.8-8.6 ms per image, one thread, lite
    PEW), which is most of an HL step's cost; parity with torch is checked at export.
    """

    def __init__(self, path: str | Path, renderer: Renderer, spec: Spec, role: str = "pew"):
        if role not in ("pew", "rgb-features"):
            raise ValueError(f"OnnxPerception runs 'pew' or 'rgb-features' models, not {role!r}")
        self.model = load_model(path, role, spec, threads=1)
        self.role, self.renderer, self.spec = role, renderer, spec
        if role == "pew":
            self.dim = spec.pew_dim
        else:
            width = self.model.session.get_outputs()[0].shape[1]
            if not isinstance(width, int):
                raise ValueError(f"{path}: rgb-features output width is not fixed ({width!r})")
            self.dim = width

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray, scans: np.ndarray) -> np.ndarray:
        if not len(poses):
            return np.zeros((0, self.dim), dtype=np.float32)
        rgb = self.renderer(world_idx, poses)
        if self.role == "rgb-features":
            return self.model.run(rgb=rgb)["features"].astype(np.float32)
        views = occupancy_view(scans, self.spec.lidar, self.spec.occupancy)
        out = self.model.run(rgb=rgb, occupancy=views)["pew"]
        return out.reshape(len(poses), -1).astype(np.float32)


class PewLabelPerception:
    """Ground-truth PEW (the oracle): labels computed from the world itself, no image."""

    def __init__(self, worlds: list[NavWorld], spec: Spec) -> None:
        self.worlds, self.spec = list(worlds), spec
        self.dim = spec.pew_dim

    def set_world(self, i: int, world: NavWorld) -> None:
        self.worlds[i] = world

    def __call__(self, world_idx: np.ndarray, poses: np.ndarray, scans: np.ndarray) -> np.ndarray:
        out = np.zeros((len(poses), self.dim), dtype=np.float32)
        for w, nav in enumerate(self.worlds):
            sel = np.flatnonzero(world_idx == w)
            if len(sel):
                labels = pew_labels(poses[sel], nav.backend.cast, nav.is_blocked, self.spec)
                out[sel] = labels.reshape(len(sel), -1)
        return out


class RgbFeaturePerception(_RenderedPerception):
    """Frozen ResNet18 trunk of the trained PEW model, global-average-pooled."""

    def __init__(self, pew_model: torch.nn.Module, renderer: Renderer) -> None:
        net = pew_model.net if isinstance(pew_model, PewOnly) else pew_model
        if not isinstance(net, PewNet):
            raise TypeError("lidar-rgb needs a PEW model to take its ResNet encoder from")
        self.net, self.renderer = net.eval(), renderer
        self.dim = net.resnet.out_channels

    @torch.no_grad()
    def __call__(self, world_idx: np.ndarray, poses: np.ndarray, scans: np.ndarray) -> np.ndarray:
        if not len(poses):
            return np.zeros((0, self.dim), dtype=np.float32)
        rgb = torch.from_numpy(self.renderer(world_idx, poses))
        return self.net.rgb_features(rgb).numpy()


def model_perception(
    state: str, path: str | Path, worlds: list[NavWorld], spec: Spec, camera: str = "raycast"
) -> PewModelPerception | RgbFeaturePerception | OnnxPerception:
    """The rendered-image input of the ``pew`` or ``lidar-rgb`` HL state from a model file.

    An ``.onnx`` path is an exported model (``pew``, or the PEW model's ``rgb-features`` export
    for ``lidar-rgb``), run by onnxruntime with its spec checked by the runtime's loader; any
    other path is a PEW checkpoint, run by torch. ``camera``: see :func:`make_renderer`.
    """
    if state not in ("pew", "lidar-rgb"):
        raise ValueError(f"state {state!r} has no model input (pew or lidar-rgb)")
    path = Path(path)
    if path.suffix != ".onnx":
        model, model_spec, _ = load_checkpoint(path)  # before rendering: a bad file fails fast
        if model_spec != spec:
            raise ValueError(
                "PEW checkpoint spec differs: " + "; ".join(spec.differences(model_spec))
            )
    renderer = make_renderer(camera, worlds, spec)
    if path.suffix == ".onnx":
        return OnnxPerception(path, renderer, spec, "pew" if state == "pew" else "rgb-features")
    if state == "pew":
        return PewModelPerception(model, renderer, spec)
    return RgbFeaturePerception(model, renderer)

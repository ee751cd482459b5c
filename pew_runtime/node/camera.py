"""The camera's path: every image the PEW model sees is decoded (a ``CompressedImage``'s JPEG or
PNG, with Pillow) and brought to the spec's size and RGB order (``ImageAdapter``) on a thread of
its own, never inside an LL tick and never in the zenoh callback that delivered it.

The image stream (``Inputs.image``) keeps the newest valid message as it came; :class:`Camera`
converts each new one as it arrives and keeps the newest converted frame, which the PEW tick
(inside the LL tick with ``navigation.decisions = "subgoal-end"``) takes as it is. A 4K raw frame
costs tens of milliseconds to shrink and a JPEG more to decode: on the tick's path that would
be a late wheel command (``benchmarks/bench_camera_path.py`` measures it). Lockstep and the
in-process ticks of tests have no camera thread and convert on demand (:meth:`Camera.frame`).

What comes off the wire is bounded before it costs anything: a compressed payload larger than
4 bytes per allowed pixel is refused in the callback (format and size only, no decoding), and
an image whose header declares more than ``sensors.image_max_pixels`` is refused after Pillow
has read the header alone, before the pixels are decoded.
"""

from __future__ import annotations

import dataclasses
import io
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from pew_runtime.contract.spec import CameraSpec
from pew_runtime.node.sensor_adapt import AdaptError, ImageAdapter
from pew_runtime.wire.types import CompressedImage, Image

if TYPE_CHECKING:
    from pew_runtime.node.inputs import Sample, Stream
    from pew_runtime.node.loops import TimeSource

COMPRESSED_FORMATS = {"jpeg": "JPEG", "png": "PNG"}  # image_transport's word -> Pillow's format
# Pillow modes that carry colour (a grey JPEG is refused as a mono8 image is)
COLOUR_MODES = ("RGB", "RGBA", "RGBX", "P", "CMYK", "YCbCr")
PILLOW_MISSING = (
    "sensors.image_transport = 'compressed' decodes JPEG/PNG with Pillow, which is not "
    "installed: pip install 'pew-nav[runtime]' (or pillow)"
)


class CameraSetupError(RuntimeError):
    """The camera path cannot run as configured (Pillow missing for compressed images)."""


def require_pillow() -> Any:
    """Pillow's ``Image`` module, or :class:`CameraSetupError` saying how to install it."""
    try:
        from PIL import Image as PILImage
    except ImportError:
        raise CameraSetupError(PILLOW_MISSING) from None
    return PILImage


def compressed_format(fmt: str) -> str | None:
    """``"jpeg"`` or ``"png"`` from a CompressedImage ``format`` (image_transport writes "jpeg",
    "bgr8; jpeg compressed bgr8", "png", "rgb8; png compressed"...); None for anything else."""
    words = fmt.lower().replace(";", " ").split()
    if "jpeg" in words or "jpg" in words:
        return "jpeg"
    return "png" if "png" in words else None


def compressed_check(max_pixels: int) -> Callable[[CompressedImage], list[str]]:
    """The callback's check of a compressed image: a known format and a bounded size, nothing
    decoded (that is the camera thread's)."""
    max_bytes = 4 * max_pixels

    def problems(msg: CompressedImage) -> list[str]:
        if compressed_format(msg.format) is None:
            return [f"compressed image format {msg.format!r}: only jpeg and png are decoded"]
        size = int(np.asarray(msg.data).size)
        if size == 0:
            return ["compressed image is empty"]
        if size > max_bytes:
            return [
                f"compressed image is {size} bytes, over {max_bytes} (sensors.image_max_pixels)"
            ]
        return []

    return problems


def decode_compressed(
    msg: CompressedImage, max_pixels: int, at_least: tuple[int, int] | None = None
) -> Image:
    """The JPEG or PNG in ``msg`` as an rgb8 :class:`Image`. The header is read first and an
    image declaring more than ``max_pixels`` refused before its pixels are decoded. A JPEG
    may be decoded at 1/2, 1/4 or 1/8 scale (Pillow's ``draft``), never below ``at_least``
    (width, height). Raises :class:`AdaptError` for anything it cannot decode."""
    pil = require_pillow()
    fmt = compressed_format(msg.format)
    if fmt is None:
        raise AdaptError(f"compressed image format {msg.format!r}: only jpeg and png are decoded")
    data = np.ascontiguousarray(msg.data, dtype=np.uint8).tobytes()
    try:
        with pil.open(io.BytesIO(data), formats=[COMPRESSED_FORMATS[fmt]]) as im:
            w, h = im.size  # from the header alone
            if w * h > max_pixels or w <= 0 or h <= 0:
                raise AdaptError(
                    f"compressed image declares {w}x{h} pixels, over sensors.image_max_pixels "
                    f"({max_pixels})"
                )
            if im.mode not in COLOUR_MODES:
                raise AdaptError(f"compressed image is {im.mode!r}: the PEW model needs colour")
            if at_least is not None and fmt == "jpeg":
                im.draft("RGB", at_least)
            rgb = np.asarray(im.convert("RGB"))
    except AdaptError:
        raise
    except Exception as exc:  # truncated or corrupt data, a format that lies
        raise AdaptError(f"cannot decode the {fmt} image: {type(exc).__name__}: {exc}") from None
    return Image(stamp=msg.stamp, data=rgb, encoding="rgb8", frame_id=msg.frame_id)


class Camera:
    """The newest image, converted for the PEW model: ``frame()`` returns a :class:`Sample`
    of an rgb8 :class:`Image` at the spec's size, with the stamp, arrival time and count of
    the message it came from."""

    def __init__(
        self,
        stream: Stream[Any],
        camera: CameraSpec,
        adapter: ImageAdapter | None,
        max_pixels: int,
        clock: TimeSource,
        counts: dict[str, int] | None = None,
    ) -> None:
        self.stream, self.camera, self.adapter, self.clock = stream, camera, adapter, clock
        self.max_pixels = max_pixels
        self.compressed = stream.kind is CompressedImage
        if self.compressed:
            require_pillow()  # refused at start, not at the first image
        self._counts = counts if counts is not None else {}
        self._counts.setdefault("image_conversion_errors", 0)
        self._lock = threading.Lock()
        self._frame: Sample[Image] | None = None
        self._failed_seq = 0
        self.last_problem = ""
        self.threaded = False  # set by run(): frame() then only reads what the thread made
        self.converted = 0
        self.converter_thread = ""  # the thread that made the newest frame (tests, benchmarks)

    def convert(self, image: Image | CompressedImage) -> np.ndarray:
        """One message as the PEW model's (height, width, 3) uint8 input; :class:`AdaptError`
        when it cannot be."""
        if isinstance(image, CompressedImage):
            image = decode_compressed(
                image, self.max_pixels, (self.camera.width, self.camera.height)
            )
        elif image.height * image.width > self.max_pixels:
            raise AdaptError(
                f"image is {image.width}x{image.height}, over sensors.image_max_pixels "
                f"({self.max_pixels})"
            )
        if self.adapter is None:
            return np.ascontiguousarray(image.data)
        return self.adapter.rgb(image)

    def _update(self, sample: Sample[Any]) -> Sample[Image] | None:
        try:
            rgb = self.convert(sample.value)
        except AdaptError as exc:
            self._counts["image_conversion_errors"] += 1
            self.last_problem = str(exc)
            self._failed_seq = sample.seq
            return None
        value = Image(sample.value.stamp, rgb, "rgb8", sample.value.frame_id)
        frame = dataclasses.replace(sample, value=value)
        with self._lock:
            if self._frame is None or frame.seq > self._frame.seq:
                self._frame = frame
            self.converted += 1
            self.converter_thread = threading.current_thread().name
        return frame

    def frame(self) -> Sample[Image] | None:
        """The newest converted frame. Without a camera thread (lockstep, tests) the stream's
        newest valid image is converted here first if it has not been yet."""
        if not self.threaded:
            newest = self.stream.latest()
            done = self._frame.seq if self._frame is not None else 0
            if newest is not None and newest.seq > max(done, self._failed_seq):
                self._update(newest)
        with self._lock:
            return self._frame

    def run(self, stop: threading.Event, poll_s: float = 0.1) -> None:
        """The camera thread: convert each new valid image as it arrives, until ``stop``."""
        self.threaded = True
        seen = 0
        while not stop.is_set():
            deadline = self.clock.now() + poll_s
            if not self.stream.wait_valid_count(seen, deadline):
                continue
            sample = self.stream.latest()
            if sample is None or sample.seq <= seen:
                continue
            seen = sample.seq
            self._update(sample)

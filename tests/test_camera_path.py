"""The camera's path (pew_runtime.node.camera): compressed JPEG/PNG images decoded with Pillow,
bounded before they are decoded, and every image converted on the camera's own thread, so the
LL tick that decides takes an array that is ready."""

from __future__ import annotations

import dataclasses
import io
import struct
import sys
import zlib

import numpy as np
import pytest

from pew_runtime.node import run_cli
from pew_runtime.node.camera import (
    CameraSetupError,
    compressed_check,
    decode_compressed,
    require_pillow,
)
from pew_runtime.node.config import RuntimeConfig, SensorsConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock, MonotonicClock
from pew_runtime.node.runtime import Runtime
from pew_runtime.node.sensor_adapt import AdaptError
from pew_runtime.wire.codec import encode
from pew_runtime.wire.types import CompressedImage, GoalPose, Image, Odometry, Scan
from tests.helpers import OPEN_ROOM, SPEC, MemoryOutputs, StubModel, stub_models, wait_until

COMPRESSED = RuntimeConfig(sensors=SensorsConfig(image_transport="compressed"))


def _file(rgb: np.ndarray, fmt: str) -> np.ndarray:
    pil = pytest.importorskip("PIL.Image")
    out = io.BytesIO()
    pil.fromarray(rgb).save(out, format=fmt)
    return np.frombuffer(out.getvalue(), np.uint8)


def _runtime(cfg: RuntimeConfig, clock) -> tuple[Runtime, StubModel]:
    seen: list[np.ndarray] = []
    models = stub_models()
    pew = StubModel(
        lambda rgb, occupancy: seen.append(rgb) or {"pew": np.full((1, 9, 5), 0.5, np.float32)}
    )
    models["pew"] = pew
    pew.seen = seen
    rt = Runtime(
        models, Inputs.create(SPEC, cfg, clock), MemoryOutputs(clock), SPEC, cfg, clock=clock
    )
    return rt, pew


@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
def test_a_compressed_image_reaches_pew_as_the_specs_rgb(fmt: str) -> None:
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[..., 0] = 200  # red, so a channel swap would show
    clock = FakeClock()
    rt, pew = _runtime(COMPRESSED, clock)
    word = {"JPEG": "bgr8; jpeg compressed bgr8", "PNG": "png"}[fmt]
    rt.inputs.image.offer_bytes(encode(CompressedImage(0.0, _file(rgb, fmt), format=word)))
    rt.inputs.scan.offer(Scan.for_spec(0.0, OPEN_ROOM, SPEC))
    assert rt.inputs.image.valid == 1, rt.inputs.image.last_problem
    rt.pew_tick(clock.now())
    (got,) = pew.seen
    assert got.shape == (1, SPEC.camera.height, SPEC.camera.width, 3) and got.dtype == np.uint8
    assert np.allclose(got[0].mean(axis=(0, 1)), (200, 0, 0), atol=3)


def test_compressed_images_are_bounded_before_they_are_decoded() -> None:
    png = _file(np.zeros((64, 64, 3), np.uint8), "PNG").tobytes()
    # The same file, its header saying 5000 x 5000 (CRC fixed): the pixels it lacks are
    # never asked for, the declared size is refused first.
    ihdr = png[16:29]
    big = struct.pack(">II", 5000, 5000) + ihdr[8:]
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + big))
    bomb = png[:16] + big + crc + png[33:]
    msg = CompressedImage(0.0, np.frombuffer(bomb, np.uint8), format="png")
    with pytest.raises(AdaptError, match="declares 5000x5000 pixels"):
        decode_compressed(msg, max_pixels=4096 * 4096)
    with pytest.raises(AdaptError, match="cannot decode the jpeg image"):
        decode_compressed(dataclasses.replace(msg, format="jpeg"), 4096 * 4096)
    grey = _file(np.zeros((8, 8), np.uint8), "PNG")
    with pytest.raises(AdaptError, match="needs colour"):
        decode_compressed(CompressedImage(0.0, grey, format="png"), 4096 * 4096)
    # In the callback: format and size alone
    check = compressed_check(max_pixels=100)
    assert check(CompressedImage(0.0, np.zeros(400, np.uint8), format="png")) == []
    assert "over 400" in check(CompressedImage(0.0, np.zeros(401, np.uint8), format="png"))[0]
    assert "only jpeg and png" in check(CompressedImage(0.0, np.zeros(4, np.uint8), "tiff"))[0]
    assert check(CompressedImage(0.0, np.zeros(0, np.uint8), "jpeg")) == [
        "compressed image is empty"
    ]


def test_an_undecodable_image_is_counted_and_keeps_nothing() -> None:
    pytest.importorskip("PIL")
    clock = FakeClock()
    rt, pew = _runtime(COMPRESSED, clock)
    junk = CompressedImage(0.0, np.frombuffer(b"\xff\xd8not a jpeg", np.uint8), "jpeg")
    rt.inputs.image.offer(junk)
    rt.inputs.scan.offer(Scan.for_spec(0.0, OPEN_ROOM, SPEC))
    rt.pew_tick(clock.now())
    rt.pew_tick(clock.now())  # the same bad image is not tried again
    assert not pew.seen and rt.counts["pew_skipped"] == 2
    assert rt.snapshot()["counts"]["image_conversion_errors"] == 1
    assert "cannot decode the jpeg image" in rt.camera.last_problem


def test_without_pillow_a_compressed_camera_is_refused_at_start(
    monkeypatch: pytest.MonkeyPatch, tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "PIL", None)  # import PIL now fails
    with pytest.raises(CameraSetupError, match=r"pip install 'pew-nav\[runtime\]'"):
        require_pillow()
    with pytest.raises(CameraSetupError):
        _runtime(COMPRESSED, FakeClock())
    cfg = tmp_path / "c.toml"
    cfg.write_text('[sensors]\nimage_transport = "compressed"\n')
    assert run_cli.main(["--config", str(cfg), "--models", str(tmp_path)]) == 2
    assert "decodes JPEG/PNG with Pillow, which is not installed" in capsys.readouterr().err
    # a robot without a camera needs no decoder
    cfg.write_text('[sensors]\nimage_transport = "compressed"\ncamera = false\n')
    assert run_cli.main(["--config", str(cfg), "--print-config"]) == 0


def test_images_are_converted_on_the_camera_thread_not_in_the_tick() -> None:
    """Started in real time, the runtime converts each image on its camera thread; the PEW
    tick (inside the deciding LL tick) then takes the converted array and converts nothing."""
    clock = MonotonicClock()
    cfg = RuntimeConfig()
    rt, pew = _runtime(cfg, clock)
    big = np.full((1080, 1920, 3), 50, np.uint8)
    with rt:
        rt.inputs.image.offer(Image(0.0, big, "bgr8"))
        assert wait_until(lambda: rt.camera.converted == 1)
        assert rt.camera.converter_thread == "pew-camera"
        calls: list[str] = []
        convert = rt.camera.convert
        rt.camera.convert = lambda image: calls.append("tick") or convert(image)
        rt.inputs.scan.offer(Scan.for_spec(0.0, OPEN_ROOM, SPEC))
        rt.inputs.odom.offer(Odometry(0.0, 0.0, 0.0, 0.0))
        rt.inputs.goal.offer(GoalPose(0.0, 3.0, 0.0))
        rt.pew_tick(clock.now())
    assert calls == []  # the tick took the camera thread's array
    assert pew.seen and pew.seen[-1].shape == (1, SPEC.camera.height, SPEC.camera.width, 3)

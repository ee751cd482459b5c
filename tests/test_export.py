"""Export of every role: ONNX checks, parity with torch, metadata, int8, the CLI."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from train_helpers import TINY_PEW, make_checkpoint

from export.cli import main as export_main
from export.metadata import get_metadata
from export.onnx_export import to_onnx
from export.parity import FP32_TOLERANCE, MIN_SAMPLES, abs_error, check_model
from export.pipeline import Exported, ExportOptions, export_int8, export_network
from export.samples import plausible_scenes, random_inputs, real_inputs
from export.wrappers import RgbFeatures, deployable
from pew_runtime.contract.models import (
    META_PREFIX,
    MODEL_ROLES,
    REQUIRED_META,
    file_sha256,
    load_model,
    load_model_set,
    read_manifest,
    role_io,
)
from pew_runtime.contract.spec import DEFAULT_SPEC, LidarSpec, Spec
from training.nets.checkpoint import ROLES, load_checkpoint
from training.nets.pew import decode
from training.pew.dataset import pack_views, write_manifest, write_shard

NETS = {
    "pew": TINY_PEW,
    "ll": {"hidden": 64},
    "hl": {"hidden": [64, 32]},
    "hl-lidar": {"hidden": [64, 32]},
    "hl-lidar-rgb": {"hidden": [64, 32], "rgb_features": 64},
    "ddpg-flat": {"hidden": 64},
    "ddqn-discrete": {"hidden": [64, 32]},
}
EXPORT_ROLES = [*NETS, "rgb-features"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Exported, Path]]:
    root = tmp_path_factory.mktemp("export")
    out = {}
    for role in EXPORT_ROLES:
        ckpt_role = "pew" if role == "rgb-features" else role
        ckpt = root / f"{ckpt_role}.pt"
        if not ckpt.exists():
            make_checkpoint(root, ckpt_role, NETS[ckpt_role])
        module, spec, state = load_checkpoint(ckpt)
        result = export_network(
            module, state, role=role, spec=spec, source=ckpt, out_path=root / f"{role}.onnx"
        )
        out[role] = (result, ckpt)
    return out


def test_runtime_knows_every_training_role() -> None:
    assert set(MODEL_ROLES) == set(ROLES) | {"rgb-features"}


@pytest.mark.parametrize("role", EXPORT_ROLES)
def test_role_round_trips_with_parity(role: str, exported: dict) -> None:
    result, _ = exported[role]
    p = result.parity
    assert p["ok"], p
    assert p["random"]["n"] >= MIN_SAMPLES and p["real"]["n"] >= MIN_SAMPLES
    assert p["max_abs"] <= FP32_TOLERANCE
    assert p["random"]["action_mismatch"] == 0 and p["real"]["action_mismatch"] == 0
    model = onnx.load(str(result.path))
    check_model(model)
    assert model.opset_import[0].version >= 17
    loaded = load_model(result.path, role, DEFAULT_SPEC)
    assert [o["name"] for o in result.outputs] == loaded.output_names


@pytest.mark.parametrize("batch", [1, 7])
def test_outputs_are_scaled_and_batched(batch: int, exported: dict) -> None:
    spec = DEFAULT_SPEC
    ll = load_model(exported["ll"][0].path, "ll", spec)
    obs = random_inputs(list(ll.info.inputs), batch, seed=batch)["obs"]
    wheels = ll.run(obs=obs)["wheel_speeds"]
    assert wheels.shape == (batch, 2) and wheels.dtype == np.float32
    actor, _, _ = load_checkpoint(exported["ll"][1])
    with torch.inference_mode():
        ref = actor(torch.from_numpy(obs)).numpy() * spec.robot.max_wheel_speed
    np.testing.assert_allclose(wheels, ref, atol=1e-4)
    assert np.all(np.abs(wheels) <= spec.robot.max_wheel_speed + 1e-4)

    hl = load_model(exported["hl"][0].path, "hl", spec)
    out = hl.run(obs=random_inputs(list(hl.info.inputs), batch, seed=batch)["obs"])
    assert out["q_values"].shape == (batch, spec.subgoals.n_actions)
    assert out["action"].dtype == np.int64
    np.testing.assert_array_equal(out["action"], out["q_values"].argmax(axis=-1))

    pew = load_model(exported["pew"][0].path, "pew", spec)
    values = pew.run(**random_inputs(list(pew.info.inputs), batch, seed=batch))["pew"]
    assert values.shape == (batch, spec.subgoals.n_grid, 5)
    assert np.all((values[..., :3] >= 0) & (values[..., :3] <= 1))
    assert np.all((values[..., 3:] >= 0) & (values[..., 3:] < math.pi + 1e-6))


def test_metadata_is_complete(exported: dict) -> None:
    for role, (result, ckpt) in exported.items():
        meta = get_metadata(onnx.load(str(result.path)))
        for key in (*REQUIRED_META, "training_config", "train_steps", "checkpoint_sha256"):
            assert META_PREFIX + key in meta, (role, key)
        for key in ("package_version", "git_commit", "net", "variant"):
            assert META_PREFIX + key in meta, (role, key)
        info = load_model(result.path, role, DEFAULT_SPEC).info
        assert info.role == role and info.dtype == "fp32" and info.spec == DEFAULT_SPEC
        assert info.checkpoint_sha256 == file_sha256(ckpt)
        assert info.train_steps == 7
        assert info.training_config == {"seed": 0, "note": "fresh init"}
        assert info.git_commit and info.package_version
        assert [t.to_dict() for t in info.inputs] == result.inputs
        assert json.loads(meta[META_PREFIX + "outputs"]) == result.outputs
    assert exported["pew"][0].variant == "tiny"
    assert exported["rgb-features"][0].outputs[0]["shape"] == ["batch", 64]
    # No stack traces or local paths left on the nodes by the exporter.
    model = onnx.load(str(exported["pew"][0].path))
    assert all(len(n.metadata_props) == 0 for n in model.graph.node)


def test_rgb_features_are_the_pew_nets_own(exported: dict) -> None:
    pew, _, _ = load_checkpoint(exported["pew"][1])
    seen = {}
    handle = pew.resnet.register_forward_hook(lambda m, i, o: seen.setdefault("trunk", o))
    rgb = torch.from_numpy(plausible_scenes(DEFAULT_SPEC, 4, 5).rgb.copy())
    occupancy = torch.zeros(4, 128, 128, dtype=torch.uint8)
    with torch.inference_mode():
        pew(rgb, occupancy)
        features = RgbFeatures(pew).eval()(rgb)
    handle.remove()
    torch.testing.assert_close(features, seen["trunk"].mean(dim=(2, 3)))
    onnx_features = load_model(exported["rgb-features"][0].path, "rgb-features", DEFAULT_SPEC)
    got = onnx_features.run(rgb=rgb.numpy())["features"]
    np.testing.assert_allclose(got, features.numpy(), atol=1e-4)


class Decode(torch.nn.Module):
    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        return decode(raw)


def test_decode_atan2_and_floor_edge_cases(tmp_path: Path) -> None:
    """atan2 becomes Atan + quadrant fix-ups in ONNX; floor-based wrapping must agree too."""
    raw = np.zeros((6, 9, 7), np.float32)
    raw[1, :, 3:] = [-1.0, 0.0, -1.0, -0.0]  # angle pi (sin +0) and -pi (sin -0)
    raw[2, :, 3:] = [0.0, 1.0, 0.0, -1.0]  # x = 0: +-pi/2
    raw[3, :, 3:] = [1.0, -1e-8, 1.0, 1e-8]  # just either side of the 0/pi seam
    raw[4, :, :3] = [-2.0, 0.5, 3.0]  # clamping
    raw[5] = np.random.default_rng(0).normal(0, 3, size=(9, 7))
    path = tmp_path / "decode.onnx"
    program = torch.onnx.export(
        Decode().eval(),
        (torch.from_numpy(raw),),
        dynamo=True,
        input_names=["raw"],
        output_names=["pew"],
        dynamic_shapes={"raw": {0: torch.export.Dim("batch", min=1)}},
        opset_version=18,
        verbose=False,
    )
    program.save(str(path))
    got = ort.InferenceSession(str(path)).run(None, {"raw": raw})[0]
    ref = decode(torch.from_numpy(raw)).numpy()
    assert abs_error("pew", got, ref).max() <= 1e-6
    np.testing.assert_array_equal(got[..., :3], ref[..., :3])
    # decode's float32 wrap maps an angle just below 0 to float32(pi), the same axis as 0.
    assert np.all((got[..., 3:] >= 0) & (got[..., 3:] <= np.float32(math.pi)))


def test_int8_tiny_pew_is_valid_and_close(exported: dict, tmp_path: Path) -> None:
    fp32, _ = exported["pew"]
    q = export_int8(fp32, DEFAULT_SPEC, tmp_path / "pew.int8.onnx", ExportOptions(latency_runs=5))
    model = onnx.load(str(q.path))
    check_model(model)
    assert any(n.op_type == "QuantizeLinear" for n in model.graph.node)  # QDQ format
    info = load_model(q.path, "pew", DEFAULT_SPEC).info
    assert info.dtype == "int8" and info.checkpoint_sha256 == fp32.checkpoint_sha256
    assert json.loads(info.metadata["quantization"])["per_channel"] is True
    acc = q.int8["accuracy"]
    assert acc["n"] >= MIN_SAMPLES
    assert acc["mae_vs_fp32"] < 0.05 and acc["max_abs_vs_fp32"] < 0.5, acc
    assert q.int8["latency"]["int8_p50_ms"] > 0


def test_opset_17_also_exports(tmp_path: Path) -> None:
    module, spec, _ = load_checkpoint(make_checkpoint(tmp_path, "ll", {"hidden": 16}))
    model, _, _ = to_onnx(deployable("ll", module, spec), "ll", spec, opset=17)
    assert model.opset_import[0].version == 17
    check_model(model)
    with pytest.raises(ValueError, match="opset 13"):
        to_onnx(module, "ll", spec, opset=13)
    with pytest.raises(ValueError, match="asked for opset 99"):
        to_onnx(deployable("ll", module, spec), "ll", spec, opset=99)


def test_cli_exports_a_directory_and_writes_the_manifest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpts = tmp_path / "ckpts"
    make_checkpoint(ckpts, "ll", {"hidden": 16})
    (ckpts / "broken.pt").write_bytes(b"not a checkpoint")
    out = tmp_path / "models"
    code = export_main(["--checkpoints", str(ckpts), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 1  # the broken checkpoint fails the run, the good one is still exported
    assert "broken.pt: not a usable pew-nav checkpoint" in captured.err
    assert "ll.onnx" in captured.out and "random max|d|" in captured.out
    manifest = read_manifest(out)
    (entry,) = manifest["models"]
    assert entry["file"] == "ll.onnx" and entry["role"] == "ll" and entry["dtype"] == "fp32"
    assert entry["parity"]["ok"] and entry["size"] == (out / "ll.onnx").stat().st_size
    models = load_model_set(out, DEFAULT_SPEC, roles=["ll"])
    assert models["ll"].info.role == "ll"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--out", "x"], "--checkpoints"),
        (["--checkpoints", "/no/such/dir"], "no checkpoint directory at /no/such/dir"),
        (["--checkpoints", ".", "--opset", "11"], "--opset must be >= 17"),
        (["--checkpoints", ".", "--samples", "10"], "--samples must be >= 256"),
        (["--checkpoints", "{empty}"], "no *.pt checkpoints in"),
    ],
)
def test_cli_rejects_bad_arguments(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("{empty}", str(tmp_path)) for a in argv]
    assert export_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_registered_as_pew_nav_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    from pew_runtime.cli.dispatch import commands
    from pew_runtime.cli.dispatch import main as pew_nav

    command = commands()["export"]
    assert (command.target, command.extra) == ("export.cli:main", "export")
    assert pew_nav(["export", "--help"]) == 0
    assert "--checkpoints" in capsys.readouterr().out


def fake_pew_dataset(root: Path, n: int, spec: Spec = DEFAULT_SPEC) -> Path:
    """A PEW data set in the on-disk format, from generated homes."""
    scenes = plausible_scenes(spec, n, 11)
    root.mkdir(parents=True)
    write_shard(
        root / "val-000.npz",
        rgb=scenes.rgb,
        occupancy=pack_views(scenes.occupancy),
        labels=scenes.pew,
        poses=np.zeros((n, 3)),
        world_seed=np.zeros(n, np.int64),
    )
    manifest = {
        "spec": spec.to_dict(),
        "shards": [{"file": "val-000.npz", "split": "val", "count": n}],
    }
    write_manifest(root, manifest)
    return root


def test_real_pew_inputs_come_from_a_data_set(tmp_path: Path) -> None:
    data = fake_pew_dataset(tmp_path / "pew", 40)
    inputs_spec, _ = role_io("pew", DEFAULT_SPEC)
    inputs, labels = real_inputs("pew", DEFAULT_SPEC, 300, inputs_spec, data=data)
    assert inputs["rgb"].shape == (300, 128, 128, 3) and inputs["occupancy"].shape == (
        300,
        128,
        128,
    )
    assert labels is not None and labels.shape == (300, 9, 5)
    scenes = plausible_scenes(DEFAULT_SPEC, 40, 11)
    np.testing.assert_array_equal(inputs["occupancy"][:40], scenes.occupancy)  # data set first
    np.testing.assert_array_equal(labels[:40], scenes.pew)
    other = dataclasses.replace(DEFAULT_SPEC, lidar=LidarSpec(range_max=8.0))
    with pytest.raises(ValueError, match=r"another spec: lidar\.range_max: 8\.0 != 5\.6"):
        real_inputs("pew", other, 10, inputs_spec, data=data)


def test_onnx_pew_perception_matches_torch(exported: dict) -> None:
    """Evaluation and HL training may read PEW through onnxruntime (what the robot runs, and
    faster); on the same rendered images and scans it must give the torch model's values."""
    from sim_bridge.worlds.catalog import load_world
    from training.envs.perception import (
        OnnxPerception,
        PewModelPerception,
        RaycastRenderer,
        RgbFeaturePerception,
    )
    from training.worlds.nav_worlds import NavWorld

    result, ckpt = exported["pew"]
    nav = NavWorld(load_world("test-b"), DEFAULT_SPEC)
    renderer = RaycastRenderer([nav], DEFAULT_SPEC)
    try:
        poses = nav.sample_free_poses(np.random.default_rng(3), 4, 0.05)
        scans = nav.backend.cast(poses)
        idx = np.zeros(len(poses), dtype=int)
        module, _, _ = load_checkpoint(ckpt)
        via_torch = PewModelPerception(module, renderer, DEFAULT_SPEC)(idx, poses, scans)
        via_onnx = OnnxPerception(result.path, renderer, DEFAULT_SPEC)(idx, poses, scans)
        feats_torch = RgbFeaturePerception(module, renderer)(idx, poses, scans)
        feats = OnnxPerception(
            exported["rgb-features"][0].path, renderer, DEFAULT_SPEC, "rgb-features"
        )
        feats_onnx = feats(idx, poses, scans)
    finally:
        renderer.close()
    assert via_onnx.shape == (4, DEFAULT_SPEC.pew_dim)
    np.testing.assert_allclose(via_onnx, via_torch, atol=1e-4)
    assert feats.dim == feats_torch.shape[1]
    np.testing.assert_allclose(feats_onnx, feats_torch, atol=1e-4)


def test_parity_bounds_the_error_relative_to_the_value():
    """float32 rounding grows with magnitude: 1.5e-4 on Q-values near 30 is rounding (it is
    what a Double DQN's export showed on an AMD CPU), 1.5e-4 on a value near 0 is not."""
    from export.parity import compare

    ref = {"q_values": np.array([[30.0, 20.0]], np.float32), "action": np.array([0])}
    close = {"q_values": ref["q_values"] + np.float32(1.5e-4), "action": np.array([0])}
    got = compare(ref, close, FP32_TOLERANCE)
    assert got.max_abs > FP32_TOLERANCE and got.max_rel < FP32_TOLERANCE
    small = {"q_values": np.array([[0.01, 0.0]], np.float32), "action": np.array([0])}
    off = {"q_values": small["q_values"] + np.float32(1.5e-4), "action": np.array([0])}
    assert compare(small, off, FP32_TOLERANCE).max_rel > FP32_TOLERANCE


def test_a_pew_net_on_a_pooled_occupancy_view_exports_and_reads_fractions(tmp_path: Path) -> None:
    """``occ_downsample`` (the micro variant) pools the 128-cell view inside the graph: the
    file keeps the robot's inputs, passes parity, and one free cell in a 2 x 2 block moves the
    output, which a binarised pooled view would not."""
    net = TINY_PEW | {"occ_downsample": 2}
    ckpt = make_checkpoint(tmp_path, "pew", net)
    module, spec, state = load_checkpoint(ckpt)
    result = export_network(
        module, state, role="pew", spec=spec, source=ckpt, out_path=tmp_path / "pew.onnx"
    )
    assert result.parity["ok"], result.parity
    session = ort.InferenceSession(str(result.path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    shapes = [i.shape[1:] for i in session.get_inputs()]
    assert shapes == [[128, 128, 3], [128, 128]]
    rgb = np.full((1, 128, 128, 3), 90, dtype=np.uint8)
    occ = np.zeros((1, 128, 128), dtype=np.uint8)
    occ[0, 60:68, 60:68] = 1
    one_more = occ.copy()
    one_more[0, 58, 60] = 1  # a quarter of one pooled cell
    a, b = (session.run(None, {names[0]: rgb, names[1]: o})[0] for o in (occ, one_more))
    assert np.abs(a - b).max() > 1e-6


@pytest.mark.parametrize("factor", [0, 3, 8])
def test_an_occupancy_pooling_that_does_not_fit_the_view_is_refused(factor: int) -> None:
    from training.nets.pew import PewNet, PewNetConfig

    with pytest.raises(ValueError, match=r"occ_downsample|occupancy\.cells"):
        PewNet(DEFAULT_SPEC, PewNetConfig(**(TINY_PEW | {"occ_downsample": factor})))


def test_the_micro_variant_costs_under_a_third_of_lite() -> None:
    """What micro is for: the multiply-adds of one image (counted on the convolutions)."""
    from training.nets.pew import PewNet, PewNetConfig

    def macs(variant: str) -> int:
        net = PewNet(DEFAULT_SPEC, PewNetConfig.preset(variant)).eval()
        total = []

        def count(m: torch.nn.Conv2d, _inp, out: torch.Tensor) -> None:
            k = m.kernel_size[0] * m.kernel_size[1]
            total.append(out.numel() * m.in_channels // m.groups * k)

        for m in net.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.register_forward_hook(count)
        with torch.no_grad():
            net(torch.zeros(1, 128, 128, 3, dtype=torch.uint8), torch.zeros(1, 128, 128).byte())
        return sum(total)

    assert macs("micro") * 3 < macs("lite")


def test_every_shipped_onnx_links_to_its_checkpoint() -> None:
    """Each shipped ONNX file names the checkpoint it was exported from by sha256, in its own
    metadata and in the manifest, and that is the checkpoint shipped beside it."""
    models = Path(__file__).resolve().parents[1] / "models"
    entries = read_manifest(models)["models"]
    assert entries
    for entry in entries:
        ckpt = models / entry["source_checkpoint"]
        assert entry["checkpoint_sha256"] == file_sha256(ckpt), entry["file"]
        assert entry["sha256"] == file_sha256(models / entry["file"]), entry["file"]
        meta = get_metadata(onnx.load(str(models / entry["file"])))
        assert meta[META_PREFIX + "checkpoint_sha256"] == entry["checkpoint_sha256"], entry["file"]

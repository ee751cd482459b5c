"""PEW data set generation, training and evaluation end to end on the tiny 'ci' presets."""

import json

import numpy as np
import pytest
import torch

from pew_runtime.contract.observation import occupancy_view
from pew_runtime.contract.spec import DEFAULT_SPEC
from training.cli import main as train_cli
from training.nets.checkpoint import load_checkpoint
from training.pew.data import DATA_PRESETS, PewDataConfig, generate
from training.pew.dataset import flip_left_right, load_split, read_manifest
from training.pew.evaluate import evaluate_checkpoints
from training.pew.train import (
    PRESETS,
    PewTrainConfig,
    build_model,
    cpu_has_amx,
    evaluate,
    train,
    use_bf16,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pew")
    return generate(PewDataConfig(out=str(root), **DATA_PRESETS["ci"]), progress=False)


def test_dataset_manifest_and_contents(dataset):
    manifest = read_manifest(dataset)
    assert manifest["counts"] == {"train": 120, "val": 40}
    train_set, val = load_split(dataset, "train"), load_split(dataset, "val")
    assert train_set.rgb.shape == (120, 128, 128, 3) and train_set.labels.shape == (120, 9, 5)
    # Held-out samples come from worlds no training sample saw.
    assert not set(train_set.world_seed) & set(val.world_seed)
    views = train_set.occupancy(np.arange(5))
    assert views.shape == (5, 128, 128) and set(np.unique(views)) <= {0, 1}
    assert train_set.rgb.std() > 10  # real renders, not blank frames


def test_generation_resumes_identically(dataset, tmp_path):
    cfg = PewDataConfig(out=str(tmp_path), **DATA_PRESETS["ci"])
    generate(cfg, progress=False)
    manifest = read_manifest(tmp_path)
    first = manifest["shards"][0]["file"]
    reference = np.load(tmp_path / first)["labels"].copy()
    (tmp_path / first).unlink()  # an interrupted run lost this shard
    generate(cfg, progress=False)
    np.testing.assert_array_equal(np.load(tmp_path / first)["labels"], reference)
    with pytest.raises(ValueError, match="another config"):
        generate(PewDataConfig(out=str(tmp_path), **{**DATA_PRESETS["ci"], "seed": 5}))


def test_flip_augmentation_is_consistent():
    """Mirroring the scan and then building the view equals mirroring the view."""
    scan = np.random.default_rng(0).uniform(0.3, 5.0, 360).astype(np.float32)
    mirrored = np.roll(scan[::-1], 1)  # beam at angle a -> beam at -a
    lidar, occ = DEFAULT_SPEC.lidar, DEFAULT_SPEC.occupancy
    view, view_m = occupancy_view(scan, lidar, occ), occupancy_view(mirrored, lidar, occ)
    labels = np.zeros((1, 9, 5), np.float32)
    labels[0, 0] = [0.5, 0.4, 0.1, 0.3, 0.3 + np.pi / 2]
    _, flipped, lab = flip_left_right(np.zeros((1, 2, 2, 3)), view[None], labels, (0.5, 0.0, -0.5))
    assert (flipped[0] != view_m).mean() < 0.01  # beam-boundary cells may differ
    np.testing.assert_allclose(lab[0, 2], [0.5, 0.4, 0.1, np.pi - 0.3, np.pi / 2 - 0.3], atol=1e-6)


def test_training_learns_and_evaluates(dataset, tmp_path):
    cfg = PewTrainConfig(data=str(dataset), out=str(tmp_path / "run"), **PRESETS["ci"])
    ckpt = train(cfg)
    val = load_split(dataset, "val")
    torch.manual_seed(0)
    _, untrained_loss = evaluate(build_model(DEFAULT_SPEC, cfg), val)
    model, _, state = load_checkpoint(ckpt)
    _, trained_loss = evaluate(model, val)
    assert state["role"] == "pew" and state["step"] == cfg.steps
    assert trained_loss < 0.7 * untrained_loss, (trained_loss, untrained_loss)
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000
    report = evaluate_checkpoints(dataset, ckpt, {"occupancy-only": ckpt})
    assert set(report["mae"]) == {"S", "d1", "d2", "th1", "th2"}
    assert set(report["baseline_mean_mae"]) == set(report["mae"])
    # Resuming a finished run with a larger budget continues from its step.
    cfg2 = PewTrainConfig(
        data=str(dataset), out=str(tmp_path / "run"), **{**PRESETS["ci"], "steps": 70}
    )
    assert load_checkpoint(train(cfg2))[2]["step"] == 70


def test_pew_eval_cli_writes_json_and_rejects_missing(dataset, tmp_path, capsys):
    cfg = PewTrainConfig(
        data=str(dataset), out=str(tmp_path / "r"), **{**PRESETS["ci"], "steps": 5}
    )
    ckpt = train(cfg)
    out = tmp_path / "report.json"
    assert (
        train_cli(
            ["pew-eval", "--data", str(dataset), "--checkpoint", str(ckpt), "--json", str(out)]
        )
        == 0
    )
    assert json.loads(out.read_text())["model"] == str(ckpt)
    assert train_cli(["pew-eval", "--data", str(dataset), "--checkpoint", "nope.pt"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_parallel_workers_make_the_same_data(dataset, tmp_path):
    generate(PewDataConfig(out=str(tmp_path), **DATA_PRESETS["ci"]), progress=False, workers=2)
    for shard in read_manifest(dataset)["shards"]:
        a, b = np.load(dataset / shard["file"]), np.load(tmp_path / shard["file"])
        np.testing.assert_array_equal(a["labels"], b["labels"])
        np.testing.assert_array_equal(a["rgb"], b["rgb"])


def test_bf16_autocast_is_chosen_by_the_cpu_and_can_be_forced(tmp_path, monkeypatch):
    """bf16 only where AMX runs it: elsewhere torch emulates it, 17x slower (docs/pew.md)."""
    amx, plain = tmp_path / "amx", tmp_path / "plain"
    amx.write_text("flags\t\t: fpu sse avx512f avx512_bf16 amx_bf16 amx_tile amx_int8\n")
    plain.write_text("flags\t\t: fpu sse avx2 avx512f avx512_bf16\n")  # bf16 ops, no AMX
    assert cpu_has_amx(amx) and not cpu_has_amx(plain)
    assert not cpu_has_amx(tmp_path / "missing")
    monkeypatch.setattr("training.pew.train.cpu_has_amx", lambda: False)
    assert use_bf16(None) is False and use_bf16(True) is True
    monkeypatch.setattr("training.pew.train.cpu_has_amx", lambda: True)
    assert use_bf16(None) is True and use_bf16(False) is False
    # The CLI passes --bf16 / --no-bf16 through and leaves the choice to the CPU otherwise.
    from training.cli import _parser
    from training.cli_util import build_config

    for argv, want in (([], None), (["--bf16"], True), (["--no-bf16"], False)):
        args = _parser().parse_args(["pew", *argv])
        assert build_config(PewTrainConfig, args, PRESETS[args.preset]).bf16 is want

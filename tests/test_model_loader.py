"""The runtime's model loader: what it refuses, and why, and that it needs no torch."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest

from pew_runtime.contract.models import (
    MANIFEST_NAME,
    META_PREFIX,
    ModelError,
    load_model,
    load_model_set,
    session_options,
)
from pew_runtime.contract.spec import DEFAULT_SPEC, LidarSpec

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory with an exported ll and hl model and their manifest."""

    from export.manifest import write_manifest
    from export.pipeline import export_network
    from training.nets.checkpoint import load_checkpoint, save_fresh_checkpoint

    root = tmp_path_factory.mktemp("models")
    done = []
    for role, net in (("ll", {"hidden": 16}), ("hl", {"hidden": [16, 8]})):
        ckpt = save_fresh_checkpoint(root / f"{role}.pt", role, DEFAULT_SPEC, net)
        module, spec, state = load_checkpoint(ckpt)
        done.append(
            export_network(
                module, state, role=role, spec=spec, source=ckpt, out_path=root / f"{role}.onnx"
            )
        )
    write_manifest(root, done)
    return root


def edited_copy(src: Path, dst: Path, **meta: str) -> Path:
    """Copy of a model with some pew_nav.* metadata replaced (or removed, for value None)."""
    model = onnx.load(str(src))
    props = {p.key: p.value for p in model.metadata_props}
    for key, value in meta.items():
        if value is None:
            props.pop(META_PREFIX + key, None)
        else:
            props[META_PREFIX + key] = value
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(dst))
    return dst


def test_loads_and_runs(models: Path) -> None:
    ll = load_model(models / "ll.onnx", "ll", DEFAULT_SPEC)
    assert ll.role == "ll" and ll.input_names == ["obs"] and ll.output_names == ["wheel_speeds"]
    obs = np.zeros((3, DEFAULT_SPEC.ll_obs_dim))  # float64 is cast to the graph's float32
    assert ll.run(obs=obs)["wheel_speeds"].shape == (3, 2)


def test_session_settings_are_explicit() -> None:
    opts = session_options(threads=3)
    assert opts.intra_op_num_threads == 3 and opts.inter_op_num_threads == 1
    assert str(opts.execution_mode).endswith("ORT_SEQUENTIAL")
    assert str(opts.graph_optimization_level).endswith("ORT_ENABLE_ALL")


def test_rejects_a_changed_spec_field_and_names_it(models: Path, tmp_path: Path) -> None:
    other = dataclasses.replace(DEFAULT_SPEC, lidar=LidarSpec(range_max=8.0))
    path = edited_copy(models / "ll.onnx", tmp_path / "ll.onnx", spec=other.to_json())
    with pytest.raises(ModelError, match=r"different spec.*lidar\.range_max: 5\.6 != 8\.0"):
        load_model(path, "ll", DEFAULT_SPEC)


def test_rejects_the_wrong_role(models: Path) -> None:
    with pytest.raises(ModelError, match="is a 'll' model, expected a 'hl' model"):
        load_model(models / "ll.onnx", "hl", DEFAULT_SPEC)


def test_rejects_a_truncated_file(models: Path, tmp_path: Path) -> None:
    data = (models / "ll.onnx").read_bytes()
    path = tmp_path / "ll.onnx"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="truncated or damaged"):
        load_model(path, "ll", DEFAULT_SPEC)


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"name,role\nll,ll\n", "is not an ONNX file"), (b"", "is empty")],
)
def test_rejects_a_non_onnx_file(content: bytes, message: str, tmp_path: Path) -> None:
    path = tmp_path / "ll.onnx"
    path.write_bytes(content)
    with pytest.raises(ModelError, match=message):
        load_model(path, "ll", DEFAULT_SPEC)


def test_rejects_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="no model file at"):
        load_model(tmp_path / "nope.onnx", "ll", DEFAULT_SPEC)


def test_rejects_a_model_without_pew_nav_metadata(models: Path, tmp_path: Path) -> None:
    path = edited_copy(models / "ll.onnx", tmp_path / "ll.onnx", role=None, spec=None)
    with pytest.raises(ModelError, match=r"lacks pew-nav metadata \(pew_nav\.role, pew_nav\.spec"):
        load_model(path, "ll", DEFAULT_SPEC)


def test_rejects_a_fixed_batch_or_wrong_size(models: Path, tmp_path: Path) -> None:
    model = onnx.load(str(models / "ll.onnx"))
    model.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 1
    onnx.save(model, str(tmp_path / "fixed.onnx"))
    with pytest.raises(ModelError, match="fixed batch size 1"):
        load_model(tmp_path / "fixed.onnx", "ll", DEFAULT_SPEC)
    with pytest.raises(ModelError, match="unknown model role"):
        load_model(models / "ll.onnx", "ll-typo", DEFAULT_SPEC)


def test_run_checks_inputs(models: Path) -> None:
    ll = load_model(models / "ll.onnx", "ll", DEFAULT_SPEC)
    with pytest.raises(ModelError, match="missing \\['obs'\\]"):
        ll.run(observation=np.zeros((1, DEFAULT_SPEC.ll_obs_dim)))
    with pytest.raises(ModelError, match="inference failed"):
        ll.run(obs=np.zeros((1, 3)))


def test_model_set_verifies_the_manifest(models: Path) -> None:
    loaded = load_model_set(models, DEFAULT_SPEC, roles=["ll", "hl"])
    assert sorted(loaded) == ["hl", "ll"]
    by_file = load_model_set(models, DEFAULT_SPEC, roles={"ll": "ll.onnx"})
    assert by_file["ll"].path.name == "ll.onnx"
    with pytest.raises(ModelError, match="lists no 'pew' model"):
        load_model_set(models, DEFAULT_SPEC, roles=["pew"])


def copy_set(models: Path, dst: Path) -> Path:
    dst.mkdir()
    for name in ("ll.onnx", "hl.onnx", MANIFEST_NAME):
        (dst / name).write_bytes((models / name).read_bytes())
    return dst


def test_model_set_rejects_a_sha256_mismatch(models: Path, tmp_path: Path) -> None:
    root = copy_set(models, tmp_path / "set")
    data = bytearray((root / "ll.onnx").read_bytes())
    data[-100] ^= 0xFF  # same size, different bytes: only the hash can tell
    (root / "ll.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelError, match=r"ll\.onnx does not match manifest\.json: sha256"):
        load_model_set(root, DEFAULT_SPEC, roles=["ll"])


def test_model_set_rejects_a_size_mismatch_and_a_bad_manifest(models: Path, tmp_path: Path) -> None:
    root = copy_set(models, tmp_path / "set")
    (root / "hl.onnx").write_bytes((root / "hl.onnx").read_bytes()[:-10])
    with pytest.raises(ModelError, match=r"hl\.onnx does not match manifest\.json: size"):
        load_model_set(root, DEFAULT_SPEC, roles=["hl"])
    (root / MANIFEST_NAME).write_text(json.dumps({"format_version": 99, "models": []}))
    with pytest.raises(ModelError, match="format_version 99"):
        load_model_set(root, DEFAULT_SPEC, roles=["ll"])
    with pytest.raises(ModelError, match=r"no manifest\.json"):
        load_model_set(tmp_path, DEFAULT_SPEC)


def test_runtime_loads_models_without_torch_or_onnx(models: Path) -> None:
    script = textwrap.dedent(
        f"""
        import sys
        from importlib.abc import MetaPathFinder

        BLOCKED = ("torch", "onnx", "onnxscript", "training", "export")

        class Block(MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is blocked in this test")
                return None

        sys.meta_path.insert(0, Block())
        import numpy as np
        from pew_runtime.contract.models import load_model, load_model_set
        from pew_runtime.contract.spec import DEFAULT_SPEC

        ll = load_model({str(models / "ll.onnx")!r}, "ll", DEFAULT_SPEC)
        out = ll.run(obs=np.zeros((2, DEFAULT_SPEC.ll_obs_dim), np.float32))
        assert out["wheel_speeds"].shape == (2, 2)
        hl = load_model_set({str(models)!r}, DEFAULT_SPEC, roles=["hl"])["hl"]
        assert hl.run(obs=np.zeros((1, DEFAULT_SPEC.hl_obs_dim)))["action"].shape == (1,)
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        assert not loaded, loaded
        print("ok")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"

"""``metadata_props`` of an exported model: the contract and provenance the runtime checks.

Keys (all prefixed ``pew_nav.``; the prefix and the required set live in
``pew_runtime.contract.models`` so writer and reader cannot drift apart):

``format_version``, ``role``, ``variant``, ``dtype`` (fp32/int8), ``spec`` (canonical spec JSON),
``inputs``/``outputs`` (JSON lists of name/shape/dtype), ``training_config`` (JSON),
``net`` (JSON network kwargs), ``train_steps``, ``checkpoint_sha256``, ``package_version``,
``git_commit``, and for int8 models ``quantization`` (JSON of how).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import onnx

from pew_runtime.contract.models import FORMAT_VERSION, META_PREFIX, TensorSpec
from pew_runtime.contract.spec import Spec

_REPO_ROOT = Path(__file__).resolve().parent.parent


def git_commit() -> str:
    """HEAD of the checkout this package runs from, or "unknown" (installed wheel, no git)."""
    try:
        out = subprocess.run(
            ["git", "-C", str(_REPO_ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def package_version() -> str:
    try:
        return importlib_metadata.version("pew-nav")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _json(value: Any) -> str:
    # default=str: a training config may hold paths or tuples; record them rather than fail.
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def build_metadata(
    *,
    role: str,
    spec: Spec,
    inputs: list[TensorSpec],
    outputs: list[TensorSpec],
    checkpoint: Mapping[str, Any],
    checkpoint_sha256: str,
    variant: str | None,
    dtype: str = "fp32",
    commit: str | None = None,
) -> dict[str, str]:
    """All ``pew_nav.*`` entries for a model exported from ``checkpoint`` (the loaded dict)."""
    entries = {
        "format_version": str(FORMAT_VERSION),
        "role": role,
        "variant": variant or "",
        "dtype": dtype,
        "spec": spec.to_json(),
        "inputs": _json([t.to_dict() for t in inputs]),
        "outputs": _json([t.to_dict() for t in outputs]),
        "training_config": _json(checkpoint.get("config", {})),
        "net": _json(checkpoint.get("net", {})),
        "train_steps": str(checkpoint.get("step", "")),
        "checkpoint_sha256": checkpoint_sha256,
        "package_version": package_version(),
        "git_commit": commit if commit is not None else git_commit(),
    }
    return {META_PREFIX + k: v for k, v in entries.items()}


def set_metadata(model: onnx.ModelProto, entries: Mapping[str, str]) -> None:
    """Replace ``entries``' keys in ``model.metadata_props``, keeping any other keys."""
    keep = [(p.key, p.value) for p in model.metadata_props if p.key not in entries]
    del model.metadata_props[:]
    for key, value in [*keep, *entries.items()]:
        prop = model.metadata_props.add()
        prop.key, prop.value = key, value


def get_metadata(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}

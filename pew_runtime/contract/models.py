"""Load exported pew-nav ONNX models on board (numpy + onnxruntime only; no torch, no onnx).

Every model file carries the contract it was trained for in its ``metadata_props``
(``pew_nav.*`` keys, written by ``export.metadata``). :func:`load_model` refuses a file that is
missing, damaged, not ONNX, unlabelled, of the wrong role, exported for a different spec, or
whose inputs/outputs do not match what the role must look like under the runtime's spec. Each
refusal is a :class:`ModelError` whose message names the problem, so a robot that will not start
says why.

:func:`load_model_set` loads a directory written by ``pew-nav export``: it reads
``manifest.json`` and checks each file's size and sha256 before the file is parsed.

The per-role I/O contract (:func:`role_io`) lives here, in the runtime, and the exporter imports
it: names, dtypes and spec-derived sizes are defined once.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from pew_runtime.cli.files import UserFileError, read_user_text
from pew_runtime.contract.roles import EXPORTED_ROLES, PEW_HRL_ROLES
from pew_runtime.contract.spec import Spec, SpecError

FORMAT_VERSION = 1  # of the pew_nav.* metadata and the manifest
META_PREFIX = "pew_nav."
REQUIRED_META = ("format_version", "role", "spec", "inputs", "outputs", "dtype")
MANIFEST_NAME = "manifest.json"
DEFAULT_ROLES = PEW_HRL_ROLES  # what the onboard runner drives
BATCH = "batch"  # name of the dynamic leading axis

# role -> what its ONNX file is (pew_runtime.contract.roles): the training roles plus
# ``rgb-features``, which is exported from a PEW checkpoint (its ResNet trunk) to feed the
# hl-lidar-rgb ablation.
MODEL_ROLES: dict[str, str] = EXPORTED_ROLES


class ModelError(RuntimeError):
    """A model file that the runtime will not run, with the reason in the message."""


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output. ``shape`` entries: an int, ``"batch"``, or None (free)."""

    name: str
    shape: tuple[int | str | None, ...]
    dtype: str  # numpy name: "float32", "uint8", "int64"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TensorSpec:
        return cls(str(data["name"]), tuple(data["shape"]), str(data["dtype"]))


def role_io(role: str, spec: Spec) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The inputs and outputs a model of ``role`` must have under ``spec``.

    A None dimension is one the spec does not fix (the RGB feature count of the hl-lidar-rgb
    ablation, the action count of the discrete baseline); the model's own metadata fills it.
    """
    b = BATCH
    rgb = TensorSpec("rgb", (b, spec.camera.height, spec.camera.width, 3), "uint8")
    n = spec.occupancy.cells
    lidar_goal = spec.lidar.policy_beams + 2

    def obs(dim: int | None) -> list[TensorSpec]:
        return [TensorSpec("obs", (b, dim), "float32")]

    def q_out(n_actions: int | None) -> list[TensorSpec]:
        return [
            TensorSpec("q_values", (b, n_actions), "float32"),
            TensorSpec("action", (b,), "int64"),
        ]

    wheels = [TensorSpec("wheel_speeds", (b, 2), "float32")]
    n_actions = spec.subgoals.n_actions
    table: dict[str, tuple[list[TensorSpec], list[TensorSpec]]] = {
        "pew": (
            [rgb, TensorSpec("occupancy", (b, n, n), "uint8")],
            [TensorSpec("pew", (b, spec.subgoals.n_grid, 5), "float32")],
        ),
        "rgb-features": ([rgb], [TensorSpec("features", (b, None), "float32")]),
        "ll": (obs(spec.ll_obs_dim), wheels),
        "ddpg-flat": (obs(spec.ll_obs_dim), wheels),
        "hl": (obs(spec.hl_obs_dim), q_out(n_actions)),
        "hl-lidar": (obs(lidar_goal), q_out(n_actions)),
        "hl-lidar-rgb": (obs(None), q_out(n_actions)),
        "ddqn-discrete": (obs(lidar_goal), q_out(None)),
    }
    if role not in table:
        raise ModelError(f"unknown model role {role!r}; known: {', '.join(MODEL_ROLES)}")
    return table[role]


@dataclass(frozen=True)
class ModelInfo:
    """The parsed ``pew_nav.*`` metadata of a model file."""

    role: str
    spec: Spec
    dtype: str  # "fp32" or "int8"
    variant: str | None
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    train_steps: int | None
    checkpoint_sha256: str
    package_version: str
    git_commit: str
    format_version: int
    training_config: dict[str, Any]
    metadata: dict[str, str]  # every pew_nav.* entry, prefix stripped, as stored


class LoadedModel:
    """An onnxruntime session plus the contract it was checked against."""

    def __init__(self, path: Path, session: ort.InferenceSession, info: ModelInfo) -> None:
        self.path = path
        self.session = session
        self.info = info
        self._inputs = {t.name: t for t in info.inputs}
        self._dtypes = {t.name: np.dtype(t.dtype) for t in info.inputs}
        self.output_names = [o.name for o in session.get_outputs()]

    @property
    def role(self) -> str:
        return self.info.role

    @property
    def input_names(self) -> list[str]:
        return list(self._inputs)

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        """Run on batched inputs by name; returns every output by name.

        Float inputs are cast to float32 (numpy maths gives float64); uint8 inputs must already
        be uint8, because casting a float image in [0, 1] would silently give a black one.
        """
        if inputs.keys() != self._inputs.keys():
            missing = set(self._inputs) - set(inputs)
            unknown = set(inputs) - set(self._inputs)
            raise ModelError(
                f"{self.path.name} takes inputs {sorted(self._inputs)}; "
                f"missing {sorted(missing)}, unknown {sorted(unknown)}"
            )
        feeds = {}
        for name, value in inputs.items():
            if type(value) is np.ndarray and value.dtype == self._dtypes[name]:
                feeds[name] = value  # the runtime's case (the LL tick every scan): as it is
                continue
            want = self._inputs[name].dtype
            arr = np.asarray(value)
            if want == "float32":
                arr = arr.astype(np.float32, copy=False)
            elif arr.dtype != np.dtype(want):
                raise ModelError(
                    f"{self.path.name}: input {name!r} must be {want}, got {arr.dtype}"
                )
            feeds[name] = arr
        try:
            values = self.session.run(None, feeds)
        except Exception as exc:  # onnxruntime's own types; its message says what is wrong
            raise ModelError(f"{self.path.name}: inference failed: {exc}") from exc
        return dict(zip(self.output_names, values, strict=True))

    def __repr__(self) -> str:
        return f"LoadedModel({self.path.name!r}, role={self.role!r}, dtype={self.info.dtype!r})"


def session_options(threads: int = 1, *, spin: bool = False) -> ort.SessionOptions:
    """Explicit settings, so latency on the robot does not depend on onnxruntime's defaults.

    One inter-op thread and sequential execution: the models are chains, and the LL, HL and PEW
    loops already run side by side. Spinning is off by default because a spinning worker burns a
    core that another loop needs; turn it on for best single-model latency.
    """
    if threads < 1:
        raise ModelError(f"threads must be >= 1, got {threads}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    return opts


def _open_session(path: Path, threads: int, spin: bool) -> ort.InferenceSession:
    if not path.is_file():
        raise ModelError(f"no model file at {path}")
    with open(path, "rb") as fh:
        head = fh.read(1)
    # Every ONNX ModelProto starts with field 1 (ir_version, varint): tag byte 0x08.
    if head != b"\x08":
        what = "is empty" if not head else "is not an ONNX file"
        raise ModelError(f"{path} {what}")
    try:
        return ort.InferenceSession(
            str(path), session_options(threads, spin=spin), providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # onnxruntime raises its own exception types
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(
            f"{path} is not a loadable ONNX model (truncated or damaged?): {first_line}"
        ) from exc


def _parse_metadata(path: Path, custom: Mapping[str, str]) -> ModelInfo:
    meta = {k[len(META_PREFIX) :]: v for k, v in custom.items() if k.startswith(META_PREFIX)}
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        names = ", ".join(META_PREFIX + k for k in missing)
        raise ModelError(
            f"{path} lacks pew-nav metadata ({names}); export it with 'pew-nav export'"
        )
    try:
        version = int(meta["format_version"])
    except ValueError as exc:
        raise ModelError(
            f"{path}: bad {META_PREFIX}format_version {meta['format_version']!r}"
        ) from exc
    if version != FORMAT_VERSION:
        raise ModelError(
            f"{path} has pew-nav metadata format {version}; this runtime reads {FORMAT_VERSION}"
        )
    try:
        spec = Spec.from_json(meta["spec"])
    except SpecError as exc:
        raise ModelError(f"{path}: its {META_PREFIX}spec is not a valid spec: {exc}") from exc
    try:
        inputs = tuple(TensorSpec.from_dict(d) for d in json.loads(meta["inputs"]))
        outputs = tuple(TensorSpec.from_dict(d) for d in json.loads(meta["outputs"]))
        config = json.loads(meta.get("training_config", "{}"))
    except (ValueError, KeyError, TypeError) as exc:
        raise ModelError(f"{path}: unreadable pew-nav metadata: {exc}") from exc
    steps = meta.get("train_steps", "")
    return ModelInfo(
        role=meta["role"],
        spec=spec,
        dtype=meta["dtype"],
        variant=meta.get("variant") or None,
        inputs=inputs,
        outputs=outputs,
        train_steps=int(steps) if steps.lstrip("-").isdigit() else None,
        checkpoint_sha256=meta.get("checkpoint_sha256", ""),
        package_version=meta.get("package_version", "unknown"),
        git_commit=meta.get("git_commit", "unknown"),
        format_version=version,
        training_config=config if isinstance(config, dict) else {},
        metadata=meta,
    )


def _session_io(args: Sequence[Any]) -> dict[str, tuple[tuple[Any, ...], str]]:
    # onnxruntime reports types as "tensor(float)"; map to numpy names.
    names = {"tensor(float)": "float32", "tensor(uint8)": "uint8", "tensor(int64)": "int64"}
    return {a.name: (tuple(a.shape), names.get(a.type, a.type)) for a in args}


def _check_io(
    path: Path,
    kind: str,
    want: Sequence[TensorSpec],
    graph: dict[str, tuple[tuple[Any, ...], str]],
    meta: Sequence[TensorSpec],
) -> None:
    """The graph must have exactly the role's tensors, with the spec's sizes and a free batch."""
    if set(graph) != {t.name for t in want}:
        raise ModelError(
            f"{path} has {kind} {sorted(graph)}, a model of this role has {[t.name for t in want]}"
        )
    if {t.name for t in meta} != set(graph):
        listed = [t.name for t in meta]
        raise ModelError(f"{path}: metadata lists {kind} {listed}, graph has {sorted(graph)}")
    for t in want:
        shape, dtype = graph[t.name]
        what = f"{path}: {kind[:-1]} {t.name!r}"
        if dtype != t.dtype:
            raise ModelError(f"{what} is {dtype}, expected {t.dtype}")
        fixed_batch = any(
            e == BATCH and isinstance(g, int) for g, e in zip(shape, t.shape, strict=False)
        )
        wrong = len(shape) != len(t.shape) or any(
            isinstance(e, int) and g != e for g, e in zip(shape, t.shape, strict=False)
        )
        if wrong:
            raise ModelError(f"{what} has shape {list(shape)}, the spec needs {list(t.shape)}")
        if fixed_batch:
            raise ModelError(f"{what} has a fixed batch size {shape[0]}; export with a dynamic one")


def load_model(
    path: str | Path, expected_role: str, spec: Spec, *, threads: int = 1, spin: bool = False
) -> LoadedModel:
    """Open ``path`` and check it against ``expected_role`` and the runtime's ``spec``."""
    path = Path(path)
    if expected_role not in MODEL_ROLES:
        raise ModelError(f"unknown model role {expected_role!r}; known: {', '.join(MODEL_ROLES)}")
    session = _open_session(path, threads, spin)
    info = _parse_metadata(path, session.get_modelmeta().custom_metadata_map)
    if info.role != expected_role:
        raise ModelError(f"{path} is a {info.role!r} model, expected a {expected_role!r} model")
    diffs = spec.differences(info.spec)
    if diffs:
        raise ModelError(
            f"{path} was exported for a different spec (runtime != model): " + "; ".join(diffs)
        )
    want_in, want_out = role_io(info.role, spec)
    _check_io(path, "inputs", want_in, _session_io(session.get_inputs()), info.inputs)
    _check_io(path, "outputs", want_out, _session_io(session.get_outputs()), info.outputs)
    return LoadedModel(path, session, info)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The ``manifest.json`` of an export directory, checked for shape, not yet for files."""
    path = Path(directory) / MANIFEST_NAME
    if not path.exists():
        raise ModelError(f"no {MANIFEST_NAME} in {directory}; run 'pew-nav export' first")
    try:
        manifest = json.loads(read_user_text(path))
    except UserFileError as exc:
        raise ModelError(f"{path} {exc}") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"{path} is not readable JSON: {exc}") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("models"), list):
        raise ModelError(f"{path} has no 'models' list")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ModelError(
            f"{path} has format_version {manifest.get('format_version')!r}; "
            f"this runtime reads {FORMAT_VERSION}"
        )
    for entry in manifest["models"]:
        if not isinstance(entry, dict) or not {"file", "role", "sha256", "size"} <= set(entry):
            raise ModelError(f"{path}: a models entry lacks file/role/sha256/size: {entry!r}")
        # Types too: a list as a role or a number as a file name would end in a traceback later.
        for key, kind in (("file", str), ("role", str), ("sha256", str), ("size", int)):
            value = entry[key]
            if not isinstance(value, kind) or isinstance(value, bool):
                raise ModelError(
                    f"{path}: models entry {key!r} must be a {kind.__name__}, got {value!r}"
                )
        _inside(Path(directory), entry["file"], path)
    return manifest


def _inside(directory: Path, name: str, manifest: Path) -> Path:
    """``directory / name`` if the name stays inside ``directory``, else refuse: a manifest must
    not make the runtime load a file from elsewhere (``../../x.onnx``, an absolute path). The
    check is on the name: a link placed in the directory is its owner's doing (whoever can
    place one could replace the file itself), and ``pew-nav eval --through-runtime`` builds
    model directories of links to the shipped files."""
    parts = Path(name).parts
    if not parts or Path(name).is_absolute() or ".." in parts:
        raise ModelError(f"{manifest}: models entry file {name!r} is outside {directory}")
    return directory / name


def verify_file(directory: Path, entry: Mapping[str, Any]) -> Path:
    """Size, then sha256, of one manifest entry's file; a mismatch names both values."""
    path = _inside(Path(directory), entry["file"], Path(directory) / MANIFEST_NAME)
    if not path.is_file():
        raise ModelError(f"{path} is listed in {MANIFEST_NAME} but missing")
    size = path.stat().st_size
    if size != entry["size"]:
        raise ModelError(
            f"{path} does not match {MANIFEST_NAME}: size {size} != {entry['size']} "
            "(file != manifest); re-export, or restore the file"
        )
    sha = file_sha256(path)
    if sha != entry["sha256"]:
        raise ModelError(
            f"{path} does not match {MANIFEST_NAME}: sha256 {sha} != {entry['sha256']} "
            "(file != manifest); re-export, or restore the file"
        )
    return path


def _select(
    entries: list[dict[str, Any]], role: str, dtype: str | None, variant: str | None
) -> dict[str, Any]:
    found = [e for e in entries if e["role"] == role]
    if not found:
        raise ModelError(f"{MANIFEST_NAME} lists no {role!r} model")
    if len(found) > 1 and dtype is not None:
        found = [e for e in found if e.get("dtype") == dtype] or found
    if len(found) > 1 and variant is not None:
        found = [e for e in found if e.get("variant") == variant] or found
    if len(found) > 1:
        files = ", ".join(e["file"] for e in found)
        raise ModelError(
            f"{MANIFEST_NAME} lists several {role!r} models ({files}); "
            f"name one, e.g. roles={{'{role}': '{found[0]['file']}'}}"
        )
    return found[0]


def load_model_set(
    directory: str | Path,
    spec: Spec,
    roles: Sequence[str] | Mapping[str, str] = DEFAULT_ROLES,
    *,
    threads: int = 1,
    dtype: str | None = None,
    variant: str | None = None,
    spin: bool = False,
) -> dict[str, LoadedModel]:
    """Load one model per role from an export directory, verified against its manifest.

    ``roles`` is either role names (the manifest must then hold one model of each role, or
    ``dtype``/``variant`` must narrow it to one) or a mapping role -> file name.
    """
    directory = Path(directory)
    entries = read_manifest(directory)["models"]
    chosen: dict[str, dict[str, Any]] = {}
    if isinstance(roles, Mapping):
        by_file = {e["file"]: e for e in entries}
        for role, name in roles.items():
            if name not in by_file:
                raise ModelError(f"{MANIFEST_NAME} in {directory} does not list {name!r}")
            chosen[role] = by_file[name]
    else:
        for role in roles:
            chosen[role] = _select(entries, role, dtype, variant)
    models = {}
    for role, entry in chosen.items():
        if entry["role"] != role:
            raise ModelError(f"{entry['file']} is listed as {entry['role']!r}, wanted {role!r}")
        path = verify_file(directory, entry)
        models[role] = load_model(path, role, spec, threads=threads, spin=spin)
    return models

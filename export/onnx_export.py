"""torch module -> ONNX ModelProto with the role's stable input/output names and a dynamic batch.

We use the torch.export-based exporter (``dynamo=True``, torch's default since 2.9). The legacy
TorchScript exporter cannot trace the PEW net with torch 2.13: ``PewNet.forward`` computes
``scale_factor`` from ``feat.shape[-1]``, which the tracer turns into a tensor, and
``F.interpolate`` then rejects it. The dynamo graphs are clean (batch norm folded into the
convolutions, no shape-computation subgraphs; the MLPs come out as Mul/Gemm/Relu/Tanh/ArgMax)
and match torch to ~2e-7. ``atan2`` has no ONNX op; the exporter writes it as Atan plus
quadrant fix-ups (Where/Less/Greater/IsNaN), whose parity the tests check at the edge cases.
It needs ``onnxscript`` (part of the ``export`` extra).
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator

import numpy as np
import onnx
import torch
from torch import nn

from export.samples import random_inputs
from pew_runtime.contract.models import MODEL_ROLES, TensorSpec, role_io
from pew_runtime.contract.spec import Spec
from training.nets.policy import ObsScale

DEFAULT_OPSET = 18  # the exporter's native opset; 17 also works (converted, checked in tests)
MIN_OPSET = 17
MAX_BATCH = 4096


def obs_scale(module: nn.Module) -> np.ndarray | None:
    """The fixed input scaling of a policy network, or None for the image models."""
    for sub in module.modules():
        if isinstance(sub, ObsScale):
            return sub.scale.detach().cpu().numpy()
    return None


def graph_io(role: str, spec: Spec, module: nn.Module) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The role's contract with every free dimension filled in from the module itself.

    Runs the module once on a batch of 2, so a network that does not fit the spec (say, an
    observation size from another lidar) fails here with a clear message, not in the runtime.
    """
    want_in, want_out = role_io(role, spec)
    scale = obs_scale(module)
    inputs = []
    for t in want_in:
        shape = list(t.shape)
        if t.name == "obs":
            assert scale is not None, f"a {role} network must start with ObsScale"
            if shape[1] is not None and shape[1] != len(scale):
                raise ValueError(
                    f"{role} network takes {len(scale)} observation values, the spec gives "
                    f"{shape[1]}"
                )
            shape[1] = len(scale)
        inputs.append(TensorSpec(t.name, tuple(shape), t.dtype))
    example = {k: torch.from_numpy(v) for k, v in random_inputs(inputs, 2).items()}
    with torch.inference_mode():
        result = module(*example.values())
    results = result if isinstance(result, tuple) else (result,)
    outputs = []
    for t, value in zip(want_out, results, strict=True):
        got = tuple(value.shape[1:])
        for exp, g in zip(t.shape[1:], got, strict=True):
            if exp is not None and exp != g:
                raise ValueError(
                    f"{role} output {t.name} has shape {got}, the spec needs {t.shape}"
                )
        outputs.append(TensorSpec(t.name, (t.shape[0], *got), t.dtype))
    return inputs, outputs


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    # The exporter logs a line per optional op library it skips (torchvision) and warns about
    # things that do not apply to inference graphs; keep the CLI's table readable.
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def to_onnx(
    module: nn.Module, role: str, spec: Spec, *, opset: int = DEFAULT_OPSET
) -> tuple[onnx.ModelProto, list[TensorSpec], list[TensorSpec]]:
    """Export a deployable (wrapped) module; returns the model and its concrete I/O."""
    if role not in MODEL_ROLES:
        raise ValueError(f"unknown role {role!r}")
    if opset < MIN_OPSET:
        raise ValueError(f"opset {opset} is too old; pew-nav exports opset >= {MIN_OPSET}")
    module = module.eval()
    inputs, outputs = graph_io(role, spec, module)
    args = tuple(torch.from_numpy(v) for v in random_inputs(inputs, 2, seed=123).values())
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    with _quiet_exporter():
        program = torch.onnx.export(
            module,
            args,
            dynamo=True,
            input_names=[t.name for t in inputs],
            output_names=[t.name for t in outputs],
            dynamic_shapes={t.name: {0: batch} for t in inputs},
            opset_version=opset,
            external_data=False,
            optimize=True,
            verbose=False,
        )
    model = program.model_proto
    # The exporter annotates every node with its Python stack trace and module path: local
    # file paths in a shipped model, and a third of a small model's bytes. Drop them.
    for node in model.graph.node:
        del node.metadata_props[:]
    model.doc_string = MODEL_ROLES[role]
    written = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    if written != opset:  # the exporter falls back to its own opset when it cannot convert
        raise ValueError(f"asked for opset {opset}, the exporter could only write {written}")
    names = ([i.name for i in model.graph.input], [o.name for o in model.graph.output])
    if names != ([t.name for t in inputs], [t.name for t in outputs]):
        raise RuntimeError(f"exported graph has I/O {names}, expected {inputs} -> {outputs}")
    return model, inputs, outputs

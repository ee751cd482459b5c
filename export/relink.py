"""Re-link exported ONNX files to a checkpoint that was re-saved without changing its weights.

``python -m export.relink --models models/`` checks, for every ONNX file in ``manifest.json``
whose recorded ``checkpoint_sha256`` no longer matches its ``source_checkpoint`` (say, after
``python -m training.nets.checkpoint --convert`` re-saved it weights-only), that the ONNX still
reproduces the re-saved checkpoint's network (the export's own parity check, on random and
synthetic inputs), and only then records the new sha256 in the file's ``pew_nav.*`` metadata and
in the manifest (with the ONNX file's new size and sha256). Nothing is re-exported or retrained;
a file that fails parity is left alone and reported (exit 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import onnx

from export.metadata import META_PREFIX, get_metadata, set_metadata
from export.onnx_export import obs_scale
from export.parity import FP32_TOLERANCE, parity
from export.samples import random_inputs, real_inputs
from export.wrappers import deployable
from pew_runtime.contract.models import MANIFEST_NAME, file_sha256, load_model
from training.nets.checkpoint import load_checkpoint

SAMPLES = 64


def relink(models: Path, *, samples: int = SAMPLES) -> list[str]:
    """Re-link every stale entry; returns one line per file looked at."""
    manifest_path = models / MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text())
    lines, changed = [], False
    for entry in manifest["models"]:
        source = entry.get("source_checkpoint")
        if not source or entry.get("dtype") != "fp32" or not (models / source).exists():
            continue
        sha = file_sha256(models / source)
        if entry.get("checkpoint_sha256") == sha:
            continue
        path = models / entry["file"]
        module, spec, _ = load_checkpoint(models / source)
        role = entry["role"]
        wrapper = deployable(role, module, spec)
        inputs = list(load_model(path, role, spec).info.inputs)
        random = random_inputs(inputs, samples, seed=0, obs_scale=obs_scale(wrapper))
        real, _ = real_inputs(role, spec, samples, inputs, seed=1)
        report = parity(wrapper, path, role, spec, random, real, real_source="synthetic rooms")
        if not report.ok:
            lines.append(
                f"{entry['file']}: parity FAILED (max abs {report.max_abs:.2e}, relative "
                f"{report.max_rel:.2e} > {FP32_TOLERANCE:g}); left"
            )
            continue
        model = onnx.load(str(path))
        assert get_metadata(model)[META_PREFIX + "checkpoint_sha256"] == entry["checkpoint_sha256"]
        set_metadata(model, {META_PREFIX + "checkpoint_sha256": sha})
        onnx.save(model, str(path))
        entry.update(checkpoint_sha256=sha, size=path.stat().st_size, sha256=file_sha256(path))
        changed = True
        lines.append(f"{entry['file']}: parity ok (max abs {report.max_abs:.2e}); linked to {sha}")
    if changed:
        manifest_path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.relink", description=__doc__)
    p.add_argument("--models", type=Path, default=Path("models"))
    args = p.parse_args(argv)
    lines = relink(args.models)
    print("\n".join(lines) or "nothing to re-link")
    return 1 if any("FAILED" in line for line in lines) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Held-out accuracy of PEW models: ``pew-nav train pew-eval``.

Reports per-value MAE on the held-out split for the trained model, for predicting the training
mean, and for the occupancy-only and RGB-only ablations when their checkpoints are given.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from training.nets.checkpoint import load_checkpoint
from training.pew.dataset import load_split
from training.pew.labels import PEW_NAMES
from training.pew.train import evaluate, pew_errors


def evaluate_checkpoints(
    data: Path,
    model: Path,
    ablations: dict[str, Path] | None = None,
    limit: int | None = None,
) -> dict[str, Any]:
    val = load_split(Path(data), "val", limit)
    net, _, state = load_checkpoint(Path(model))
    pred, _ = evaluate(net, val)
    labels = val.labels[: len(pred)]
    errors = pew_errors(pred, labels)
    baseline = np.broadcast_to(np.asarray(state["label_mean"]), labels.shape)
    base_errors = pew_errors(baseline, labels)
    report: dict[str, Any] = {
        "model": str(model),
        "variant": state["config"]["variant"],
        "train_steps": state["step"],
        "samples": len(labels),
        "mae": {k: errors[k] for k in PEW_NAMES},
        "baseline_mean_mae": {k: base_errors[k] for k in PEW_NAMES},
        "th1_median_deg_elongated": errors["th1_median_deg_elongated"],
        "baseline_th1_median_deg_elongated": base_errors["th1_median_deg_elongated"],
        "elongated_fraction": errors["elongated_fraction"],
        "ablations": {},
    }
    for name, path in (ablations or {}).items():
        abl_net, _, abl_state = load_checkpoint(Path(path))
        abl_pred, _ = evaluate(abl_net, val)
        abl = pew_errors(abl_pred, labels)
        report["ablations"][name] = {
            "model": str(path),
            "train_steps": abl_state["step"],
            "mae": {k: abl[k] for k in PEW_NAMES},
            "th1_median_deg_elongated": abl["th1_median_deg_elongated"],
        }
    return report


def format_report(report: dict[str, Any]) -> str:
    cols = ["model", "mean baseline", *report["ablations"]]
    lines = [
        f"PEW held-out MAE ({report['samples']} samples, {report['variant']}, "
        f"{report['train_steps']} steps)",
        "| value | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for k in PEW_NAMES:
        row = [report["mae"][k], report["baseline_mean_mae"][k]]
        row += [a["mae"][k] for a in report["ablations"].values()]
        lines.append(f"| {k} | " + " | ".join(f"{v:.4f}" for v in row) + " |")
    lines.append(
        f"th1 median error on elongated free space (d1 > 2 d2): "
        f"{report['th1_median_deg_elongated']:.1f} deg "
        f"(mean baseline {report['baseline_th1_median_deg_elongated']:.1f} deg)"
    )
    return "\n".join(lines)


def write_report(report: dict[str, Any], path: Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=1))

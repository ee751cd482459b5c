"""Supervised training of the PEW model: ``pew-nav train pew --preset ci|default|paper``.

Seeded, resumable (checkpoint every ``save_every`` steps and at the end), with a progress bar,
a learning-curve PNG and the resolved config saved in the checkpoint and beside it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from pew_runtime.contract.spec import Spec
from training.nets.checkpoint import build_network, read_checkpoint, save_checkpoint
from training.nets.pew import PewNetConfig, decode, pew_loss
from training.pew.dataset import PewArrays, flip_left_right, load_split, read_manifest
from training.pew.labels import PEW_NAMES

ABLATIONS = ("none", "occupancy-only", "rgb-only")


@dataclass
class PewTrainConfig:
    data: str = "data/pew"
    out: str = "runs/pew"
    variant: str = "lite"
    ablation: str = "none"  # "occupancy-only" / "rgb-only" blank the other input
    steps: int = 6000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    flip_augment: bool = True
    # bf16 autocast: None = on only where the CPU has AMX tiles (see use_bf16)
    bf16: bool | None = None
    seed: int = 0
    eval_every: int = 500
    eval_samples: int = 1000
    save_every: int = 500
    threads: int = 2
    train_limit: int | None = None

    def __post_init__(self) -> None:
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {ABLATIONS}, got {self.ablation!r}")
        if self.steps <= 0 or self.batch_size <= 0:
            raise ValueError("steps and batch_size must be positive")


PRESETS: dict[str, dict[str, Any]] = {
    "ci": dict(
        variant="tiny",
        steps=60,
        batch_size=16,
        eval_every=30,
        eval_samples=64,
        save_every=30,
        warmup_steps=5,
        lr=3e-3,
    ),
    "default": dict(variant="lite", steps=4000, batch_size=32),
    "paper": dict(variant="full", steps=20000, batch_size=64, lr=1e-3),
}


def cpu_has_amx(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the CPU's flags list ``amx_bf16`` (Linux; elsewhere False)."""
    try:
        return "amx_bf16" in cpuinfo.read_text().split()
    except OSError:
        return False


def use_bf16(requested: bool | None) -> bool:
    """Resolve ``PewTrainConfig.bf16``. With AMX a bf16 conv is ~2x faster than fp32 (docs/pew.md);
    without it torch emulates bf16: a lite training step (batch 32) took 6.1 s against 0.35 s in
    fp32 on a 2-vCPU AMD EPYC (Zen 2, AVX2 only), so ``None`` means fp32 there."""
    return cpu_has_amx() if requested is None else requested


def net_kwargs(cfg: PewTrainConfig) -> dict[str, Any]:
    return PewNetConfig.preset(cfg.variant).to_dict() | {"ablation": cfg.ablation}


def build_model(spec: Spec, cfg: PewTrainConfig) -> torch.nn.Module:
    return build_network("pew", spec, net_kwargs(cfg))


def batch_tensors(
    data: PewArrays, index: np.ndarray, flip: np.ndarray | None, grid_y: tuple[float, ...]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rgb, views, labels = data.rgb[index], data.occupancy(index), data.labels[index]
    if flip is not None and flip.any():
        rgb, views, labels = rgb.copy(), views.copy(), labels.copy()
        f_rgb, f_views, f_lab = flip_left_right(rgb[flip], views[flip], labels[flip], grid_y)
        rgb[flip], views[flip], labels[flip] = f_rgb, f_views, f_lab
    return (
        torch.from_numpy(np.ascontiguousarray(rgb)),
        torch.from_numpy(np.ascontiguousarray(views)),
        torch.from_numpy(np.ascontiguousarray(labels)),
    )


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between axis angles in [0, pi) (an axis at 179 deg is 1 deg from one at 0)."""
    d = np.abs(a - b) % math.pi
    return np.minimum(d, math.pi - d)


def pew_errors(pred: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Per-value MAE (angles circular) and the median th1 error on elongated free space."""
    out = {}
    for k, name in enumerate(PEW_NAMES):
        if k < 3:
            out[name] = float(np.abs(pred[..., k] - labels[..., k]).mean())
        else:
            out[name] = float(angle_error(pred[..., k], labels[..., k]).mean())
    elongated = labels[..., 1] > 2 * labels[..., 2]
    th1 = angle_error(pred[..., 3], labels[..., 3])[elongated]
    out["th1_median_deg_elongated"] = float(np.degrees(np.median(th1))) if th1.size else math.nan
    out["elongated_fraction"] = float(elongated.mean())
    return out


@torch.no_grad()
def evaluate(
    model: torch.nn.Module, data: PewArrays, limit: int | None = None, batch_size: int = 128
) -> tuple[np.ndarray, float]:
    """Decoded predictions (n, 9, 5) and the mean loss over the first ``limit`` samples."""
    model.eval()
    n = len(data) if limit is None else min(limit, len(data))
    outs, loss_sum = [], 0.0
    for start in range(0, n, batch_size):
        idx = np.arange(start, min(start + batch_size, n))
        rgb, views, labels = batch_tensors(data, idx, None, ())
        raw = model(rgb, views)
        loss_sum += float(pew_loss(raw, labels)) * len(idx)
        outs.append(decode(raw).numpy())
    return np.concatenate(outs), loss_sum / max(n, 1)


def mean_labels(labels: np.ndarray) -> np.ndarray:
    """The predict-the-mean baseline (9, 5): plain means for S, d1, d2 and the axial mean
    (mean of the doubled-angle vector) for the angles."""
    out = labels.mean(axis=0).astype(np.float32)
    for k in (3, 4):
        c, s = np.cos(2 * labels[..., k]).mean(0), np.sin(2 * labels[..., k]).mean(0)
        out[:, k] = np.mod(0.5 * np.arctan2(s, c), math.pi)
    return out


def _lr(cfg: PewTrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def plot_curve(history: dict[str, list], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(history["step"], history["loss"], lw=0.8, label="train loss")
    if history["eval_step"]:
        ax[0].plot(history["eval_step"], history["val_loss"], "o-", label="held-out loss")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].legend()
    for name in ("S", "d1", "d2"):
        ax[1].plot(history["eval_step"], [m[name] for m in history["val_mae"]], "o-", label=name)
    ax[1].set_xlabel("step")
    ax[1].set_ylabel("held-out MAE")
    ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(cfg: PewTrainConfig) -> Path:
    """Train (or resume) and return the checkpoint path."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"

    manifest = read_manifest(Path(cfg.data))
    spec = Spec.from_dict(manifest["spec"])
    train_data = load_split(Path(cfg.data), "train", cfg.train_limit)
    val_data = load_split(Path(cfg.data), "val", cfg.eval_samples)
    label_mean = mean_labels(train_data.labels)
    model = build_model(spec, cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: dict[str, list] = {
        "step": [],
        "loss": [],
        "eval_step": [],
        "val_loss": [],
        "val_mae": [],
    }
    step, wall = 0, 0.0
    if ckpt_path.exists():
        state = read_checkpoint(ckpt_path)
        if state["config"] != dataclasses.asdict(cfg) | {"steps": state["config"]["steps"]}:
            raise ValueError(f"{ckpt_path} was trained with another config; use a new --out")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["train_state"]["optimizer"])
        step, wall, history = state["step"], state["wall_s"], state["history"]
        rng = np.random.default_rng([cfg.seed, step])  # fresh but reproducible stream

    def save() -> None:
        save_checkpoint(
            ckpt_path,
            role="pew",
            model=model,
            net=net_kwargs(cfg),
            spec=spec,
            config=dataclasses.asdict(cfg),
            step=step,
            wall_s=wall,
            label_mean=label_mean,
            history=history,
            data_manifest={k: manifest[k] for k in ("config", "counts")},
            train_state={"optimizer": opt.state_dict()},
        )
        (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1))
        plot_curve(history, out / "learning_curve.png", f"PEW {cfg.variant} ({cfg.ablation})")

    bf16 = use_bf16(cfg.bf16)
    print(
        f"pew {cfg.variant}: {'bf16 autocast' if bf16 else 'fp32'}"
        + (" (chosen for this CPU; --bf16 / --no-bf16 to override)" if cfg.bf16 is None else "")
    )
    grid_y = spec.subgoals.grid_y
    symmetric = tuple(sorted(grid_y)) == tuple(sorted(-y for y in grid_y))
    bar = tqdm(
        total=cfg.steps, initial=step, desc=f"pew {cfg.variant}", unit="step", mininterval=2.0
    )
    while step < cfg.steps:
        t0 = time.perf_counter()
        model.train()
        for group in opt.param_groups:
            group["lr"] = _lr(cfg, step)
        idx = rng.integers(0, len(train_data), cfg.batch_size)
        flip = rng.random(cfg.batch_size) < 0.5 if cfg.flip_augment and symmetric else None
        rgb, views, labels = batch_tensors(train_data, idx, flip, grid_y)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            raw = model(rgb, views)
        loss = pew_loss(raw.float(), labels)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        wall += time.perf_counter() - t0
        history["step"].append(step)
        history["loss"].append(loss.item())
        bar.update(1)
        bar.set_postfix(loss=f"{history['loss'][-1]:.4f}")
        if step % cfg.eval_every == 0 or step == cfg.steps:
            pred, val_loss = evaluate(model, val_data)
            history["eval_step"].append(step)
            history["val_loss"].append(val_loss)
            history["val_mae"].append(pew_errors(pred, val_data.labels[: len(pred)]))
        if step % cfg.save_every == 0 or step == cfg.steps:
            save()
    bar.close()
    return ckpt_path

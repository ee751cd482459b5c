"""Episode logs and learning-curve pictures (like the paper's Fig. 8)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class EpisodeLog:
    steps: list[int] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    outcomes: list[str] = field(default_factory=list)

    def add(self, step: int, ret: float, outcome: str) -> None:
        self.steps.append(int(step))
        self.returns.append(float(ret))
        self.outcomes.append(outcome)

    def recent_mean(self, window: int = 100) -> float:
        return float(np.mean(self.returns[-window:])) if self.returns else float("nan")

    def recent_success(self, window: int = 100) -> float:
        recent = self.outcomes[-window:]
        return sum(o == "arrived" for o in recent) / len(recent) if recent else float("nan")

    def state(self) -> dict[str, Any]:
        return {"steps": self.steps, "returns": self.returns, "outcomes": self.outcomes}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> EpisodeLog:
        return cls(list(state["steps"]), list(state["returns"]), list(state["outcomes"]))


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if len(values) < window:
        return values
    kernel = np.ones(window) / window
    return np.convolve(values, kernel, mode="valid")


def plot_learning_curve(
    logs: EpisodeLog | dict[str, EpisodeLog],
    path: Path,
    title: str,
    window: int = 100,
    x_label: str = "environment steps",
) -> None:
    """Smoothed episode return and success rate against environment steps (an HL's steps are
    its decisions); several logs (one per method) share the axes, as in Fig. 8."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    named = logs if isinstance(logs, dict) else {"": logs}
    fig, (ax_r, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    for name, log in named.items():
        if not log.returns:
            continue
        w = max(1, min(window, len(log.returns) // 5 or 1))
        steps = np.asarray(log.steps)[w - 1 :]
        ax_r.plot(steps, _smooth(np.asarray(log.returns), w), label=name or None)
        success = np.asarray([o == "arrived" for o in log.outcomes], dtype=float)
        ax_s.plot(steps, _smooth(success, w), label=name or None)
    for ax in (ax_r, ax_s):
        ax.set_xlabel(x_label)
        # 100k, not 100000: six-digit tick labels ran into each other at 400k steps.
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax_r.set_ylabel(f"episode return (mean of {window})")
    ax_s.set_ylabel("success rate")
    ax_s.set_ylim(-0.02, 1.02)
    if len(named) > 1:
        ax_r.legend()
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)

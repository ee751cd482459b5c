"""Evaluation outputs: JSON, markdown tables shaped like the paper's Tables I/II, a grouped bar
chart, and trajectory pictures on the world map (like Fig. 7)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.world import draw_world, load_world

METHOD_TITLES = {
    "pew-hrl": "Ours (PEW-HRL)",
    "ddpg-flat": "Continuous space [2]",
    "ddqn-discrete": "Discrete space [3]",
    "hl-lidar": "Lidar + Target",
    "hl-lidar-rgb": "Lidar + Target + RGB",
}


def write_json(report: dict[str, Any], path: Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=1))


# The paper's two tables: the baselines (Table I) and the state ablations (Table II).
PAPER_TABLES = {
    "Table I (baselines)": ("pew-hrl", "ddpg-flat", "ddqn-discrete"),
    "Table II (ablations)": ("hl-lidar", "hl-lidar-rgb", "pew-hrl"),
}


def merge_reports(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One report from runs over disjoint methods on the same episode set (e.g. methods
    evaluated in parallel processes); refuses runs whose episode sets differ."""
    if not reports:
        raise ValueError("nothing to merge")
    same = ("worlds", "bins", "episodes", "seed", "episode_time_s", "spec")
    first = reports[0]["config"]
    methods: list[str] = []
    results: list[dict[str, Any]] = []
    for rep in reports:
        cfg = rep["config"]
        differ = [k for k in same if cfg.get(k) != first.get(k)]
        if differ:
            raise ValueError(f"cannot merge runs with different {', '.join(differ)}")
        dup = [m for m in cfg["methods"] if m in methods]
        if dup:
            raise ValueError(f"method(s) {', '.join(dup)} appear in more than one run")
        methods += cfg["methods"]
        results += rep["results"]
    return {"results": results, "config": {**first, "methods": methods}}


def markdown_tables(report: dict[str, Any]) -> str:
    """The paper's Tables I and II (for the methods present), then the other metrics."""
    methods = report["config"]["methods"]
    out = []
    for title, columns in PAPER_TABLES.items():
        present = [m for m in columns if m in methods]
        if len(present) > 1 and set(present) != set(methods):
            out += [f"### {title}", "", success_table(report, present), ""]
    out += [success_table(report, methods), "", metrics_table(report)]
    return "\n".join(out)


def success_table(report: dict[str, Any], methods: list[str]) -> str:
    """Success rates per world and bin, one column per method (the Table I/II layout)."""
    rows = report["results"]
    worlds = report["config"]["worlds"]
    bins = [f"{lo:g}-{hi:g}" for lo, hi in report["config"]["bins"]]
    cell = {(r["method"], r["world"], r["bin"]): r for r in rows}
    n = report["config"]["episodes"]
    out = [f"Success rate ({n} episodes per cell, 95% Wilson interval in brackets)", ""]
    out.append(
        "| Env | Target range | " + " | ".join(METHOD_TITLES.get(m, m) for m in methods) + " |"
    )
    out.append("|---|---|" + "---|" * len(methods))
    for w in worlds:
        for k, b in enumerate(bins):
            vals = []
            for m in methods:
                r = cell.get((m, w, b))
                if r is None:
                    vals.append("-")
                else:
                    lo, hi = r["success_ci95"]
                    vals.append(f"{100 * r['success_rate']:.1f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
            out.append(f"| {w if k == 0 else ''} | {b} m | " + " | ".join(vals) + " |")
    out.append(
        "| **mean** | | "
        + " | ".join(
            f"{100 * np.mean([r['success_rate'] for r in rows if r['method'] == m]):.1f}%"
            for m in methods
        )
        + " |"
    )
    return "\n".join(out)


def metrics_table(report: dict[str, Any]) -> str:
    out = [
        "| method | world | bin | success | collision | timeout | SPL | path m | time s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        out.append(
            f"| {r['method']} | {r['world']} | {r['bin']} | {r['success_rate']:.3f} | "
            f"{r['collision_rate']:.3f} | {r['timeout_rate']:.3f} | {r['spl']:.3f} | "
            f"{r['mean_path_length_m']:.2f} | {r['mean_time_s']:.1f} |"
        )
    return "\n".join(out) + "\n"


def bar_chart(report: dict[str, Any], path: Path) -> None:
    """Grouped bars: success rate per bin averaged over worlds, one bar per method, with the
    spread of the per-world Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["results"]
    methods = report["config"]["methods"]
    bins = [f"{lo:g}-{hi:g}" for lo, hi in report["config"]["bins"]]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(methods)
    for k, m in enumerate(methods):
        means = [
            np.mean([r["success_rate"] for r in rows if r["method"] == m and r["bin"] == b] or [0])
            for b in bins
        ]
        x = np.arange(len(bins)) + (k - (len(methods) - 1) / 2) * width
        ax.bar(x, means, width, label=METHOD_TITLES.get(m, m))
    ax.set_xticks(np.arange(len(bins)), [f"{b} m" for b in bins])
    ax.set_ylabel("success rate (mean over worlds)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title(
        f"Success by start-goal distance, {report['config']['episodes']} episodes per cell"
    )
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_trajectories(
    report: dict[str, Any], raw: dict, directory: Path, per_cell: int = 2
) -> list[Path]:
    """One picture per world and bin with each method's first episodes, start/goal marked and
    (for HL methods) the chosen subgoals as circles."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    worlds, bins = report["config"]["worlds"], report["config"]["bins"]
    colours = ["tab:green", "tab:red", "tab:purple", "tab:orange", "tab:cyan"]
    paths = []
    for wi, name in enumerate(worlds):
        world = load_world(name)
        for bi, (lo, hi) in enumerate(bins):
            for e in range(per_cell):
                trajectories, points = [], []
                for mk, m in enumerate(report["config"]["methods"]):
                    records = raw.get((m, wi, bi), [])
                    if e >= len(records):
                        continue
                    rec = records[e]
                    xy = np.asarray(rec["trajectory"])
                    trajectories.append((xy, f"{m}: {rec['outcome']}", colours[mk % len(colours)]))
                    points += [
                        (sx, sy, None, colours[mk % len(colours)]) for sx, sy in rec["subgoals"]
                    ]
                    if mk == 0:
                        points.append((*xy[0], "start", "tab:orange"))
                        points.append((*rec["goal"], "goal", "tab:blue"))
                if trajectories:
                    path = directory / f"{name}_{lo:g}-{hi:g}m_{e}.png"
                    draw_world(
                        world,
                        path,
                        trajectories=trajectories,
                        points=points,
                        title=f"{name}, {lo:g}-{hi:g} m, episode {e}",
                    )
                    paths.append(path)
    return paths

"""Evaluation outputs: JSON, markdown tables shaped like the paper's Tables I/II, a grouped bar
chart, and trajectory pictures on the world map (like Fig. 7)."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.worlds.access import MAP_SUFFIXES
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.draw import draw_world
from training.envs.episodes import TIMEOUT_CAUSES, looping_measures
from training.evaluation.evaluate import split_method

# Which episodes of a cell --trajectories draws (drawn_episodes).
DRAW_PICKS = ("first", "failures", "looping")
METHOD_TITLES = {
    "pew-hrl": "Ours (PEW-HRL)",
    "ddpg-flat": "Continuous space [2]",
    "ddqn-discrete": "Discrete space [3]",
    "hl-lidar": "Lidar + Target",
    "hl-lidar-rgb": "Lidar + Target + RGB",
    "dwa": "DWA (classical)",
    "hl-oracle": "Oracle PEW (ground truth)",
}


def method_title(method: str) -> str:
    """A method's column title (``METHOD+shield``: METHOD's title, with the safety layer)."""
    base, shielded = split_method(method)
    title = METHOD_TITLES.get(base, base)
    return f"{title} + shield" if shielded else title


def write_json(report: dict[str, Any], path: Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=1))


# The paper's two tables: the baselines (Table I, plus the classical DWA) and the state
# ablations (Table II).
PAPER_TABLES = {
    "Table I (baselines)": ("pew-hrl", "ddpg-flat", "ddqn-discrete", "dwa"),
    "Table II (ablations)": ("hl-lidar", "hl-lidar-rgb", "pew-hrl"),
}


def merge_reports(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One report from runs on the same episode keying (seed, bins, episodes, time limit,
    spec) over disjoint cells: other methods, other world entries, or both (e.g. methods or
    worlds evaluated in parallel processes). Episodes are keyed by world identity, so a cell
    has the same episodes in whichever run it ran; refuses a cell that two runs both hold."""
    if not reports:
        raise ValueError("nothing to merge")
    same = ("bins", "episodes", "seed", "episode_time_s", "spec")
    first = reports[0]["config"]
    methods: list[str] = []
    worlds: list[str] = []
    results: list[dict[str, Any]] = []
    cells: set[tuple[str, str, str, Any]] = set()
    for rep in reports:
        cfg = rep["config"]
        differ = [k for k in same if cfg.get(k) != first.get(k)]
        if differ:
            raise ValueError(f"cannot merge runs with different {', '.join(differ)}")
        for row in rep["results"]:
            cell = (row["method"], row["world"], row["bin"], row.get("model_seed"))
            if cell in cells:
                raise ValueError(
                    f"method {row['method']} on {row['world']} {row['bin']} m appears in more "
                    "than one run"
                )
            cells.add(cell)
        methods += [m for m in cfg["methods"] if m not in methods]
        worlds += [w for w in cfg["worlds"] if w not in worlds]
        results += rep["results"]
    warnings = [w for rep in reports for w in rep.get("warnings", [])]
    config = {**first, "methods": methods, "worlds": worlds}
    for rep in reports:  # keep every run's method-specific settings (dwa, model_seeds)
        for key in ("dwa", "model_seeds"):
            if key in rep["config"]:
                config[key] = rep["config"][key]
    merged = {"results": results, "config": config, "warnings": sorted(set(warnings))}
    return finalize(merged)


def finalize(report: dict[str, Any]) -> dict[str, Any]:
    """Add what is computed from the results: paired comparisons and the seed spread."""
    from training.evaluation.stats import comparisons, seed_spread

    report["comparisons"] = comparisons(report["results"])
    spread = seed_spread(report["results"])
    if spread:
        report["seed_spread"] = spread
    return report


def markdown_tables(report: dict[str, Any]) -> str:
    """The paper's Tables I and II (for the methods present), then the other metrics."""
    methods = report["config"]["methods"]
    out = []
    for title, columns in PAPER_TABLES.items():
        present = [m for m in columns if m in methods]
        if len(present) > 1 and set(present) != set(methods):
            out += [f"### {title}", "", success_table(report, present), ""]
    out += [success_table(report, methods), "", metrics_table(report)]
    for extra in (looping_table(report), comparisons_table(report), seed_table(report)):
        if extra:
            out += [extra]
    return "\n".join(out)


def success_table(report: dict[str, Any], methods: list[str]) -> str:
    """Success rates per world and bin, one column per method (the Table I/II layout)."""
    rows = [r for r in report["results"] if r.get("model_seed", 0) == 0]
    worlds = report["config"]["worlds"]
    bins = [f"{lo:g}-{hi:g}" for lo, hi in report["config"]["bins"]]
    cell = {(r["method"], r["world"], r["bin"]): r for r in rows}
    n = report["config"]["episodes"]
    out = [f"Success rate ({n} episodes per cell, 95% Wilson interval in brackets)", ""]
    out.append("| Env | Target range | " + " | ".join(method_title(m) for m in methods) + " |")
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
    """Every row's figures; the behaviour columns are means per episode (HL methods only)."""
    out = [
        "| method | seed | world | bin | success | collision | timeout | SPL | SCT | path m | "
        "time s | decisions | rotations | reversals | abandoned |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def opt(r: dict[str, Any], key: str) -> str:
        v = r.get(f"mean_{key}")
        return "-" if v is None else f"{v:.1f}"

    for r in report["results"]:
        out.append(
            f"| {r['method']} | {r.get('model_seed', '-')} | {r['world']} | {r['bin']} | "
            f"{r['success_rate']:.3f} | {r['collision_rate']:.3f} | {r['timeout_rate']:.3f} | "
            f"{r['spl']:.3f} | {r.get('sct', float('nan')):.3f} | "
            f"{r['mean_path_length_m']:.2f} | {r['mean_time_s']:.1f} | "
            + " | ".join(
                opt(r, k)
                for k in ("decisions", "rotation_decisions", "turn_reversals", "abandoned_subgoals")
            )
            + " |"
        )
    return "\n".join(out) + "\n"


def looping_table(report: dict[str, Any]) -> str:
    """Per row: how much its episodes went round in circles (means per episode) and why its
    timeouts ran out of time (``training.envs.episodes.timeout_cause``); empty without them."""
    rows = [r for r in report["results"] if "mean_cell_revisits" in r]
    if not rows:
        return ""
    out = [
        "| method | seed | world | bin | timeouts | cell revisits | backward subgoals | "
        "s since best | " + " | ".join(TIMEOUT_CAUSES) + " |",
        "|---|---|---|---|---|---|---|---|" + "---|" * len(TIMEOUT_CAUSES),
    ]
    for r in rows:
        causes = r.get("timeout_causes", {})
        out.append(
            f"| {r['method']} | {r.get('model_seed', '-')} | {r['world']} | {r['bin']} | "
            f"{round(r['timeout_rate'] * r['n'])} | {r['mean_cell_revisits']:.1f} | "
            f"{r['mean_backward_subgoals']:.1f} | {r['mean_time_since_best_s']:.1f} | "
            + " | ".join(str(causes.get(c, 0)) for c in TIMEOUT_CAUSES)
            + " |"
        )
    return "\n".join(out) + "\n"


def comparisons_table(report: dict[str, Any], pooled_only: bool = True) -> str:
    """McNemar tests of every method pair (pooled over worlds per bin by default); ``**`` marks
    p < 0.05."""
    rows = [c for c in report.get("comparisons", []) if not pooled_only or c["world"] == "all"]
    if not rows:
        return ""
    out = [
        "Paired comparisons (exact McNemar on the same episodes; a_only / b_only: episodes only "
        "a / only b arrived; ** p < 0.05)",
        "",
        "| a | b | world | bin | n | a_only | b_only | p | |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in rows:
        mark = "**" if c["p_value"] < 0.05 else ""
        better = c["a"] if c["a_only"] > c["b_only"] else c["b"]
        note = f"{better} higher" if mark else ""
        out.append(
            f"| {c['a']} | {c['b']} | {c['world']} | {c['bin']} | {c['n']} | {c['a_only']} | "
            f"{c['b_only']} | {mark}{c['p_value']:.3g}{mark} | {note} |"
        )
    return "\n".join(out) + "\n"


def seed_table(report: dict[str, Any]) -> str:
    rows = report.get("seed_spread", [])
    if not rows:
        return ""
    out = [
        "Across training seeds (success per seed, mean and sample sd)",
        "",
        "| method | world | bin | per seed | mean | sd |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        per = ", ".join(f"{v:.2f}" for v in r["success_per_seed"])
        out.append(
            f"| {r['method']} | {r['world']} | {r['bin']} | {per} | {r['success_mean']:.3f} | "
            f"{r['success_sd']:.3f} |"
        )
    return "\n".join(out) + "\n"


def bar_chart(report: dict[str, Any], path: Path) -> None:
    """Grouped bars: success rate per bin averaged over worlds, one bar per method, with the
    spread of the per-world Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in report["results"] if r.get("model_seed", 0) == 0]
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
        ax.bar(x, means, width, label=method_title(m))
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


def _file_stem(name: str) -> str:
    """A world entry as a file name: a map path contributes its stem only, so pictures land in
    the directory asked for (a path joined to an absolute map path would replace it)."""
    stem = Path(name).stem if name.lower().endswith(MAP_SUFFIXES) else name
    return re.sub(r"[^A-Za-z0-9_.-]", "_", stem)


def drawn_episodes(raw: dict, methods: Sequence[str], cell: tuple[int, int], pick: str, n: int):
    """Indices of the episodes of one (world entry, bin) cell to draw: the first ``n``, or with
    ``pick="failures"`` the first ``n`` that some method did not arrive in, or with
    ``pick="looping"`` the ``n`` timeouts with the most cell revisits (every method drives the
    same episodes, so index ``e`` is one start and goal for all of them)."""
    if pick not in DRAW_PICKS:
        raise ValueError(f"pick must be one of {', '.join(DRAW_PICKS)}, got {pick!r}")
    records = [raw.get((m, *cell), []) for m in methods]
    count = max((len(r) for r in records), default=0)
    if pick == "first":
        return list(range(min(n, count)))
    if pick == "looping":  # the timeouts that came back to the same places most often
        revisits = {}
        for r in records:
            for e, rec in enumerate(r):
                if rec["outcome"] == "timeout":
                    m = looping_measures(
                        rec["trajectory"], rec.get("subgoals", ()), rec["goal"], 0.0
                    )
                    revisits[e] = max(revisits.get(e, 0), m["cell_revisits"])
        return sorted(revisits, key=lambda e: (-revisits[e], e))[:n]
    failed = [
        e for e in range(count) if any(e < len(r) and r[e]["outcome"] != "arrived" for r in records)
    ]
    return failed[:n]


def draw_trajectories(
    report: dict[str, Any], raw: dict, directory: Path, per_cell: int = 2, pick: str = "first"
) -> list[Path]:
    """One picture per world entry, bin and drawn episode (:func:`drawn_episodes`) with each
    method's path, start/goal marked and (for HL methods) the chosen subgoals as circles."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    entries, bins = report["config"]["worlds"], report["config"]["bins"]
    colours = ["tab:green", "tab:red", "tab:purple", "tab:orange", "tab:cyan", "tab:brown"]
    loaded: dict[str, Any] = {}
    paths = []
    for wi, entry in enumerate(entries):
        for bi, (lo, hi) in enumerate(bins):
            cell = (wi, bi)
            for e in drawn_episodes(raw, report["config"]["methods"], cell, pick, per_cell):
                trajectories, points, world_name = [], [], None
                for mk, m in enumerate(report["config"]["methods"]):
                    records = raw.get((m, wi, bi), [])
                    if e >= len(records):
                        continue
                    rec = records[e]
                    world_name = rec.get("world_name", entry)
                    xy = np.asarray(rec["trajectory"])
                    trajectories.append((xy, f"{m}: {rec['outcome']}", colours[mk % len(colours)]))
                    points += [
                        (sx, sy, None, colours[mk % len(colours)]) for sx, sy in rec["subgoals"]
                    ]
                    if mk == 0:
                        points.append((*xy[0], "start", "tab:orange"))
                        points.append((*rec["goal"], "goal", "tab:blue"))
                if trajectories and world_name is not None:
                    if world_name not in loaded:
                        loaded[world_name] = load_world(world_name)
                    stem = f"{_file_stem(entry)}_{lo:g}-{hi:g}m_{e}"
                    path = directory / f"{stem}{'_failed' if pick == 'failures' else ''}.png"
                    draw_world(
                        loaded[world_name],
                        path,
                        trajectories=trajectories,
                        points=points,
                        title=f"{Path(world_name).name}, {lo:g}-{hi:g} m, episode {e}",
                    )
                    paths.append(path)
    return paths

"""``pew-nav eval --through-runtime``: the evaluation's episodes through the deployed stack.

The same episode set as the in-process evaluation
(:func:`training.evaluation.evaluate.episode_set`), but
every episode is driven by what runs on the robot: per method, ``pew-nav sim --lockstep`` (the
bridge) and ``pew-nav run --sim-time`` (the ONNX runtime) run as separate processes on loopback
zenoh (a free port, multicast off), and this process only resets episodes through the bridge's
``sim/reset`` queryable and waits for their ending on ``sim/episode``. A world change is a reset
that names the world (the bridge reloads it), so one bridge serves every world.

The records are the in-process ones (outcome, path length, time, geodesic, trajectory, chosen
subgoals), so ``summarise`` and the markdown/JSON/PNG reports work unchanged, and
:func:`agreement` compares them episode by episode with an in-process run.

Which differences are left and how each was aligned: ``docs/runtime.md`` section 9.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from tqdm import tqdm

from pew_runtime.contract.models import MANIFEST_NAME, ModelError, file_sha256, read_manifest
from pew_runtime.contract.navigation import DECISIONS  # the runtime's navigation.decisions values
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from pew_runtime.wire.codec import decode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    BRIDGE_PORT,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import DecodeError, Diagnostics, Odometry, Subgoal, WheelCommand
from sim_bridge.bridge.protocol import (
    EpisodeQueryError,
    EpisodeStatus,
    ResetRequest,
    episode_status,
    reset_episode,
    sim_keys,
)
from sim_bridge.stack.launch import (
    BRIDGE_READY,
    LOCKSTEP_TIMEOUT_S,
    Launcher,
    LaunchError,
    pew_nav,
)
from sim_bridge.worlds.splits import entry_worlds
from training.envs.base import Task
from training.envs.episodes import build_episode_set
from training.evaluation.evaluate import (
    CHECKPOINTS,
    EvalConfig,
    cell_row,
    report_config,
    split_method,
)

# The model sets ``pew-nav run`` drives (pew_runtime.node ROLES and LIDAR_ROLES):
# which checkpoints of training.evaluation.evaluate.CHECKPOINTS each method exports to.
RUNTIME_METHODS = {
    "pew-hrl": ("policy", "ll", "pew"),
    "hl-lidar": ("policy", "ll"),
    "dwa": (),  # navigation.controller = "dwa": no model files
}
PHYSICS = ("kinematic", "pybullet")
CAMERA = ("every-step", "spec")
EPISODE_WALL_LIMIT_S = 900.0  # one episode, at worst (120 s sim at ~1.5x real time)
START_TIMEOUT_S = 90.0
# Diagnostics counters kept per method: what would explain a disagreement (a bridge command
# timeout zeroes the wheels for a step; an abandoned subgoal or an unsynced image is a runtime
# path the env does not have).
RUNTIME_COUNTERS = (
    "decisions", "reached", "rotated", "timed_out", "abandoned", "arrivals", "contacts",
    "errors", "hl_waiting_for_pew", "sim_odom_unsynced", "sim_image_unsynced",
)  # fmt: skip
BRIDGE_COUNTERS = ("command_timeouts", "stale_commands", "bad_commands")


@dataclass
class RuntimeEvalOptions:
    physics: str = "kinematic"  # the bridge's --physics
    decisions: str = "subgoal-end"  # the runtime's navigation.decisions
    # "every-step": the bridge renders each step, so PEW sees the decision pose exactly, as
    # the env; "spec": at the spec's camera rate (5 Hz), so a decision's image is up to one
    # camera period old, as a robot's camera gives it.
    camera: str = "every-step"
    keep_logs: Path | None = None  # write the processes' stderr here


def check_methods(methods: tuple[str, ...]) -> None:
    """ValueError naming every method the runtime cannot drive, and why."""
    bad = [m for m in methods if split_method(m)[0] not in RUNTIME_METHODS]
    if bad:
        raise ValueError(
            f"{', '.join(bad)} cannot run through the runtime: it drives "
            f"{', '.join(RUNTIME_METHODS)} (model roles pew/hl/ll or hl-lidar/ll, or the DWA "
            "controller); flat "
            "baselines and hl-lidar-rgb are evaluated in-process only (drop --through-runtime)"
        )


def method_model_dir(models: Path, method: str, out: Path) -> Path:
    """A model directory holding exactly ``method``'s ONNX set (a manifest subset + links).

    Refuses an ONNX file exported from another checkpoint than the ``.pt`` next to it (the
    in-process evaluation runs the ``.pt``): comparing two different policies says nothing.
    """
    method = split_method(method)[0]  # METHOD+shield runs METHOD's models
    if not RUNTIME_METHODS[method]:  # a classical controller: nothing to export or check
        out.mkdir(parents=True, exist_ok=True)
        return out
    try:
        manifest = read_manifest(models)
    except ModelError as exc:
        raise FileNotFoundError(str(exc)) from None
    by_file = {e["file"]: e for e in manifest["models"]}
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for part in RUNTIME_METHODS[method]:
        checkpoint = models / CHECKPOINTS[method][part]
        onnx = checkpoint.with_suffix(".onnx").name
        entry = by_file.get(onnx)
        if entry is None:
            raise FileNotFoundError(
                f"{method} through the runtime needs {models / onnx} listed in "
                f"{models / MANIFEST_NAME} (run 'pew-nav export --checkpoints {models} "
                f"--out {models}')"
            )
        exported_from = entry.get("checkpoint_sha256")
        if checkpoint.exists() and exported_from and file_sha256(checkpoint) != exported_from:
            raise ValueError(
                f"{models / onnx} was exported from another checkpoint than {checkpoint}; "
                f"re-export ('pew-nav export --checkpoints {models} --out {models}') so both "
                "paths run the same policy"
            )
        target = out / onnx
        target.unlink(missing_ok=True)
        try:
            target.symlink_to((models / onnx).resolve())
        except OSError:  # no symlinks here: a copy does as well
            shutil.copyfile(models / onnx, target)
        entries.append(entry)
    (out / MANIFEST_NAME).write_text(json.dumps({**manifest, "models": entries}, indent=1))
    return out


class _Listener:
    """Episode endings, odometry, subgoals and answered commands, from zenoh callbacks.

    Callbacks only decode and append under a lock: nothing blocks in zenoh's threads.
    """

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.endings: dict[int, EpisodeStatus] = {}
        self.commands = 0
        self.odom: list[tuple[float, float, float]] = []  # (stamp, x, y) of this episode
        self.subgoals: list[tuple[float, float, float]] = []  # (stamp, x, y)
        self.diagnostics: dict[str, dict[str, str]] = {}  # status name -> newest values
        self.diagnostics_seen = 0

    def on_episode(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            status = EpisodeStatus.from_json(sample.payload.to_bytes())
            if status.state.terminal:
                with self.cond:
                    self.endings[status.episode] = status
                    self.cond.notify_all()

    def on_odom(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            o = decode(Odometry, sample.payload.to_bytes())
            with self.cond:
                self.odom.append((o.stamp, o.x, o.y))

    def on_subgoal(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            s = decode(Subgoal, sample.payload.to_bytes())
            with self.cond:
                self.subgoals.append((s.stamp, s.x, s.y))

    def on_diagnostics(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            statuses = decode(Diagnostics, sample.payload.to_bytes()).status
            with self.cond:
                for status in statuses:
                    self.diagnostics[status.name] = dict(status.values)
                self.diagnostics_seen += 1
                self.cond.notify_all()

    def counters(self, wait_s: float = 2.5) -> dict[str, int]:
        """The runtime's and bridge's counters from diagnostics sent after this call."""
        with self.cond:
            seen = self.diagnostics_seen
            self.cond.wait_for(lambda: self.diagnostics_seen >= seen + 2, wait_s)
            merged = {k: v for values in self.diagnostics.values() for k, v in values.items()}
        wanted = (*RUNTIME_COUNTERS, *BRIDGE_COUNTERS)
        return {k: int(merged[k]) for k in wanted if k in merged and merged[k].isdigit()}

    def on_command(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            decode(WheelCommand, sample.payload.to_bytes())
            with self.cond:
                self.commands += 1

    def begin(self) -> None:
        with self.cond:
            self.odom, self.subgoals = [], []

    def wait_end(self, episode: int, timeout: float) -> EpisodeStatus | None:
        with self.cond:
            self.cond.wait_for(lambda: episode in self.endings, timeout)
            return self.endings.get(episode)


@dataclass
class _Stack:
    """The bridge and runtime processes of one method, and our session to them."""

    launcher: Launcher
    session: zenoh.Session
    listener: _Listener

    def dead(self) -> str:
        """'' while both run, else which exited, with the tail of its log."""
        child = self.launcher.dead()
        return "" if child is None else child.exit_text()


def runtime_config_text(method: str, cfg: EvalConfig, opts: RuntimeEvalOptions) -> str:
    """The TOML the harness gives ``pew-nav run``: the in-process evaluation's rules, written
    out, so that a runtime default (the shield is on by default) never changes a table."""
    method, shielded = split_method(method)
    shield = cfg.shield or shielded
    text = f'[navigation]\ndecisions = "{opts.decisions}"\n'
    if method == "dwa":
        text += 'controller = "dwa"\n'
    elif cfg.no_turn_back:  # --no-turn-back; a policy trained with the rule gets it unasked
        text += "no_turn_back = true\n"
    if method != "dwa":  # the runtime's default is on; the paper's tables run without it
        text += f"shield = {'true' if shield else 'false'}\n"
    if method == "dwa" or shield:
        text += "[dwa]\n" + "".join(f"{k} = {v!r}\n" for k, v in cfg.dwa.items())
    return text


@contextlib.contextmanager
def _stack(
    method: str, models: Path, cfg: EvalConfig, opts: RuntimeEvalOptions, workdir: Path
) -> Iterator[_Stack]:
    port = free_loopback_port()
    if port == BRIDGE_PORT:  # never the robot's default port (tests run beside a bridge)
        port = free_loopback_port()
    config = workdir / f"runtime-{method}.toml"
    config.write_text(runtime_config_text(method, cfg, opts))
    every_step = ["--camera-every-step"] if opts.camera == "every-step" else []
    bridge = pew_nav(
        "sim", "--world", entry_worlds(cfg.worlds[0])[0], "--port", str(port), "--lockstep",
        "--physics", opts.physics, *every_step,
        "--time-limit", str(cfg.episode_time_s), "--lockstep-timeout", str(LOCKSTEP_TIMEOUT_S),
    )  # fmt: skip
    runtime = pew_nav(
        "run", *(["--models", str(models)] if method != "dwa" else []), "--sim-time",
        "--config", str(config), "--connect", f"tcp/127.0.0.1:{port}",
    )  # fmt: skip
    # SIGTERM on the way out: both stop cleanly (the runtime's last message is a zero command).
    with Launcher(opts.keep_logs or workdir) as launcher:
        sim = launcher.start("'pew-nav sim'", bridge, log=f"{method}-bridge.log")
        # Started at once: the runtime loads its models while the bridge builds the world.
        launcher.start("'pew-nav run'", runtime, log=f"{method}-runtime.log")
        try:
            launcher.wait_line(sim, BRIDGE_READY, START_TIMEOUT_S)
        except LaunchError as exc:
            raise RuntimeError(f"{method}: the stack did not start: {exc}") from None
        conf = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])
        assert not check_network_rule(conf)  # loopback only, multicast off
        with open_session(conf) as session:
            listener = _Listener()
            k, sk = keys("robot0"), sim_keys("robot0")
            subs = [
                session.declare_subscriber(sk.episode, listener.on_episode),
                session.declare_subscriber(k.odom, listener.on_odom),
                session.declare_subscriber(k.subgoal, listener.on_subgoal),
                session.declare_subscriber(k.cmd_wheels, listener.on_command),
                session.declare_subscriber(k.diagnostics, listener.on_diagnostics),
            ]
            stack = _Stack(launcher, session, listener)
            # The runtime must answer scans before the first reset, or it misses the goal
            # (docs/bridge.md section 3).
            try:
                launcher.wait_for(
                    lambda: listener.commands, "bridge and runtime did not start talking",
                    START_TIMEOUT_S,
                )  # fmt: skip
            except LaunchError as exc:
                raise RuntimeError(f"{method}: the stack did not start: {exc}") from None
            try:
                yield stack
            finally:
                for sub in subs:
                    sub.undeclare()


def _run_episode(stack: _Stack, world: str, task: Task, time_limit_s: float) -> dict[str, Any]:
    listener = stack.listener
    listener.begin()
    request = ResetRequest(
        world=world,
        start=tuple(float(v) for v in task.start),  # type: ignore[arg-type]
        goal=(float(task.goal[0]), float(task.goal[1])),
        time_limit_s=time_limit_s,
    )
    t0 = time.monotonic()
    try:
        reply = reset_episode(stack.session, request, timeout_s=60.0)
    except EpisodeQueryError as exc:
        raise RuntimeError(f"the bridge refused an episode in {world}: {exc}") from exc
    deadline = t0 + EPISODE_WALL_LIMIT_S
    status = None
    while status is None:
        status = listener.wait_end(reply.episode, 2.0)
        if status is not None:
            break
        if problem := stack.dead():
            raise RuntimeError(f"a process died during an episode: {problem}")
        with contextlib.suppress(EpisodeQueryError):  # a missed publication: ask
            polled = episode_status(stack.session)
            if polled.episode == reply.episode and polled.state.terminal:
                status = polled
        if time.monotonic() > deadline:
            raise RuntimeError(f"episode {reply.episode} in {world} did not end in time")
    wall = time.monotonic() - t0
    # Steps strictly before the ending one; the ending pose is the status's own.
    end = reply.stamp + status.time_s - 1e-6
    with listener.cond:
        odom = [(t, x, y) for t, x, y in listener.odom if reply.stamp - 1e-6 <= t < end]
        subgoals = [(t, x, y) for t, x, y in listener.subgoals if reply.stamp - 1e-6 <= t < end]
    # A rotation's subgoal message is the current position; the env logs grid subgoals only.
    at = {round(t, 6): (x, y) for t, x, y in odom}
    grid = [(x, y) for t, x, y in subgoals if at.get(round(t, 6)) != (x, y)]
    # What the messages show of the HL's behaviour: which way a rotation turned and why a
    # subgoal ended are not on the wire, so those two counts stay unknown (None) here.
    behaviour = {
        "decisions": len(subgoals),
        "rotation_decisions": len(subgoals) - len(grid),
        "turn_reversals": None,
        "abandoned_subgoals": None,
    }
    trajectory = [(float(task.start[0]), float(task.start[1]))]
    trajectory += [(x, y) for _, x, y in odom[1:]] + [tuple(status.pose[:2])]
    if reply.geodesic_m is not None and not math.isclose(
        reply.geodesic_m, task.geodesic, rel_tol=1e-6, abs_tol=1e-6
    ):
        print(
            f"pew-nav eval: note: the bridge's geodesic {reply.geodesic_m:.3f} m differs from "
            f"the episode set's {task.geodesic:.3f} m",
            file=sys.stderr,
        )
    return {
        "world": task.world,
        "outcome": status.state.value,
        "time_s": float(status.time_s),
        "path_length_m": float(status.path_length_m),
        "geodesic_m": float(task.geodesic),
        "goal": tuple(task.goal),
        "trajectory": trajectory,
        "subgoals": grid,
        "wall_s": wall,
        **behaviour,
    }


def evaluate_through_runtime(
    cfg: EvalConfig,
    opts: RuntimeEvalOptions | None = None,
    spec: Spec = DEFAULT_SPEC,
    progress: bool = True,
    workdir: Path | None = None,
) -> tuple[dict[str, Any], dict[tuple[str, int, int], list[dict]]]:
    """Like :func:`training.evaluation.evaluate.evaluate`, through bridge + runtime processes."""
    import tempfile

    opts = opts or RuntimeEvalOptions()
    check_methods(cfg.methods)
    if opts.physics not in PHYSICS or opts.decisions not in DECISIONS or opts.camera not in CAMERA:
        raise ValueError(f"physics in {PHYSICS}, decisions in {DECISIONS}, camera in {CAMERA}")
    eps = build_episode_set(cfg.worlds, cfg.bins, cfg.episodes, cfg.seed, spec)
    total = len(cfg.methods) * sum(len(t) for t in eps.cells.values())
    bar = tqdm(total=total, desc="eval (runtime)", unit="episode", disable=not progress)
    results, raw = [], {}
    walls: dict[str, list[float]] = {}
    counters: dict[str, dict[str, int]] = {}
    with tempfile.TemporaryDirectory(prefix="pew-eval-") as tmp:
        work = Path(workdir or tmp)
        # Every method's model set first, so a stale export fails before anything runs.
        model_dirs = {
            m: method_model_dir(Path(cfg.models), m, work / f"models-{m}") for m in cfg.methods
        }
        for method in cfg.methods:
            with _stack(method, model_dirs[method], cfg, opts, work) as stack:
                # Counted from here: a command timeout while the runtime was still starting
                # (the bridge's first scan can go out before it subscribed) changes nothing.
                base = stack.listener.counters()
                for (wi, bi), cell in eps.cells.items():
                    records = []
                    for e in cell:
                        bar.set_postfix(method=method, world=cfg.worlds[wi])
                        task = Task(e.world, e.start, e.goal, e.geodesic)
                        name = eps.names[e.world]
                        rec = _run_episode(stack, name, task, cfg.episode_time_s)
                        records.append(rec)
                        walls.setdefault(method, []).append(rec["wall_s"])
                        bar.update(1)
                    results.append(cell_row(cfg, eps, method, (wi, bi), records, spec))
                    raw[(method, wi, bi)] = records
                counters[method] = {
                    k: v - base.get(k, 0) for k, v in stack.listener.counters().items()
                }
    bar.close()
    config = {
        **report_config(cfg, spec),
        "through_runtime": {
            "physics": opts.physics,
            "decisions": opts.decisions,
            "camera": opts.camera,
        },
    }
    timing = {
        m: {
            "episodes": len(w),
            "mean_wall_s": sum(w) / len(w),
            "sim_s_per_wall_s": sum(
                r["time_s"] for (mm, _, _), recs in raw.items() if mm == m for r in recs
            )
            / max(sum(w), 1e-9),
        }
        for m, w in walls.items()
    }
    report = {"results": results, "config": config, "timing": timing, "counters": counters}
    return report, raw


def episode_ids(cfg: EvalConfig) -> dict[tuple[int, int], list[str]]:
    return {
        (wi, bi): [f"{w}/{lo:g}-{hi:g}/{k}" for k in range(cfg.episodes)]
        for wi, w in enumerate(cfg.worlds)
        for bi, (lo, hi) in enumerate(cfg.bins)
    }


def agreement(
    cfg: EvalConfig,
    in_process: dict[tuple[str, int, int], list[dict]],
    through_runtime: dict[tuple[str, int, int], list[dict]],
) -> dict[str, dict[str, Any]]:
    """Per method: the fraction of episodes with the same outcome both ways, ``n``, and every
    disagreeing episode (``world/bin/index``) with both outcomes; path-length differences of
    the agreeing ones say how close the two runs drove."""
    ids = episode_ids(cfg)
    out: dict[str, dict[str, Any]] = {}
    for method in cfg.methods:
        same, n, diffs, gaps = 0, 0, [], []
        for (wi, bi), names in ids.items():
            a = in_process.get((method, wi, bi), [])
            b = through_runtime.get((method, wi, bi), [])
            for name, ra, rb in zip(names, a, b, strict=False):
                n += 1
                if ra["outcome"] == rb["outcome"]:
                    same += 1
                    gaps.append(abs(ra["path_length_m"] - rb["path_length_m"]))
                else:
                    diffs.append(
                        {"episode": name, "in_process": ra["outcome"], "runtime": rb["outcome"]}
                    )
        gaps.sort()
        out[method] = {
            "agreement": same / n if n else math.nan,
            "n": n,
            "same": same,
            "disagreements": diffs,
            "path_length_diff_m": {
                "median": gaps[len(gaps) // 2] if gaps else math.nan,
                "max": gaps[-1] if gaps else math.nan,
            },
        }
    return out


def agreement_lines(table: dict[str, dict[str, Any]]) -> list[str]:
    lines = []
    for method, a in table.items():
        line = (
            f"agreement {method}: {a['same']}/{a['n']} episodes = {a['agreement']:.1%} same "
            f"outcome; path length |diff| median {a['path_length_diff_m']['median']:.3f} m, "
            f"max {a['path_length_diff_m']['max']:.3f} m"
        )
        if a["disagreements"]:
            shown = ", ".join(
                f"{d['episode']} ({d['in_process']} vs {d['runtime']})"
                for d in a["disagreements"][:8]
            )
            more = len(a["disagreements"]) - 8
            line += f"; differ: {shown}" + (f" and {more} more" if more > 0 else "")
        lines.append(line)
    return lines

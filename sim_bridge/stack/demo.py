"""``pew-nav demo``: the deployed stack end to end.

Starts the pybullet bridge and the onboard runtime as separate processes talking over loopback
zenoh (multicast off), asks the bridge for an episode at the requested start-goal distance, shows
progress live, prints the outcome and saves the trajectory with the chosen subgoals on the map
(like the paper's Fig. 7c). Lockstep by default (deterministic, faster than real time);
``--realtime`` runs both at wall-clock speed as on a robot.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from tqdm import tqdm

from pew_runtime.cli.args import Parser, guard
from pew_runtime.wire.codec import decode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import free_loopback_port, zenoh_config
from pew_runtime.wire.types import DecodeError, Diagnostics, Odometry, Subgoal, WheelCommand
from sim_bridge.bridge.protocol import (
    EpisodeQueryError,
    ResetRequest,
    episode_status,
    reset_episode,
)
from sim_bridge.stack.launch import BRIDGE_READY, LOCKSTEP_TIMEOUT_S, Launcher, pew_nav
from sim_bridge.worlds.catalog import load_world
from sim_bridge.worlds.draw import draw_world
from sim_bridge.worlds.ros_map import has_map_frame, map_from_world

ENDED = ("arrived", "collision", "timeout")


class Recorder:
    """Collects odometry, subgoals, commands and the runtime's LL loop diagnostics.

    Callbacks only append under a lock: nothing blocks in zenoh's threads.
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.trajectory: list[tuple[float, float]] = []
        self.subgoals: list[tuple[float, float]] = []
        self.commands = 0
        self.command_stamps: list[float] = []
        self.ll_overruns = 0
        self.recording = False

    def on_odom(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            odom = decode(Odometry, bytes(sample.payload))
            with self.lock:
                if self.recording:
                    self.trajectory.append((odom.x, odom.y))

    def on_subgoal(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            sub = decode(Subgoal, bytes(sample.payload))
            with self.lock:
                if self.recording and (not self.subgoals or self.subgoals[-1] != (sub.x, sub.y)):
                    self.subgoals.append((sub.x, sub.y))

    def on_command(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            cmd = decode(WheelCommand, bytes(sample.payload))
            with self.lock:
                self.commands += 1
                if self.recording:
                    self.command_stamps.append(cmd.stamp)

    def on_diagnostics(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(DecodeError):
            for status in decode(Diagnostics, bytes(sample.payload)).status:
                if status.name.endswith("ll loop") and "overruns" in status.values:
                    with self.lock:
                        self.ll_overruns = int(status.values["overruns"])


def _parse_band(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"bad distance {text!r}: expected LOW-HIGH, e.g. 8-10"
        ) from None
    if not 0 <= lo < hi:
        raise argparse.ArgumentTypeError(f"bad distance {text!r}: need 0 <= LOW < HIGH")
    return lo, hi


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="pew-nav demo", description=__doc__)
    p.add_argument(
        "--world",
        default="test-c",
        help="world name (test-c, val-03, ...), seed, a ROS map .yaml or a Gazebo SDF .world "
        "(default test-c)",
    )
    p.add_argument("--distance", type=_parse_band, default=(8.0, 10.0), help="start-goal band, m")
    p.add_argument("--seed", type=int, default=0, help="seeds the start/goal draw")
    p.add_argument("--models", default="models", help="exported model directory")
    p.add_argument("--json", type=Path, help="write the outcome JSON here")
    p.add_argument("--png", type=Path, default=Path("demo.png"), help="trajectory picture")
    p.add_argument("--realtime", action="store_true", help="wall-clock speed instead of lockstep")
    p.add_argument("--time-limit", type=float, default=120.0, help="episode limit, sim seconds")
    p.add_argument("--port", type=int, help="bridge port on 127.0.0.1 (default: a free one)")
    p.add_argument(
        "--runtime-config",
        type=Path,
        metavar="TOML",
        help="the runtime's config (pew-nav run --config), e.g. [navigation] shield = false "
        "for the paper's LL without the safety layer",
    )
    p.add_argument(
        "--record",
        type=Path,
        metavar="BAG",
        help="the runtime records every topic to this new rosbag2 bag (pew-nav replay BAG)",
    )
    return p


def run_demo(args: argparse.Namespace) -> dict[str, Any]:
    world = load_world(args.world)  # fail early, with the world module's message
    if not Path(args.models, "manifest.json").exists():
        raise FileNotFoundError(f"no exported models in {args.models} (run 'pew-nav export')")
    port = args.port or free_loopback_port()
    bridge = pew_nav(
        "sim",
        "--world",
        str(args.world),
        "--port",
        str(port),
        "--time-limit",
        str(args.time_limit),
    )
    runtime = pew_nav("run", "--models", str(args.models), "--connect", f"tcp/127.0.0.1:{port}")
    if args.runtime_config is not None:
        if not args.runtime_config.is_file():
            raise FileNotFoundError(f"no runtime config {args.runtime_config}")
        runtime += ["--config", str(args.runtime_config)]
    if not args.realtime:
        bridge += ["--lockstep", "--lockstep-timeout", str(LOCKSTEP_TIMEOUT_S)]
        runtime.append("--sim-time")
    if args.record is not None:
        runtime += ["--record", str(args.record)]
    rec = Recorder()
    ns_keys = keys("robot0")
    with contextlib.ExitStack() as stack:
        launcher = stack.enter_context(Launcher())
        sim = launcher.start("pew-nav sim", bridge)
        launcher.start("pew-nav run", runtime)  # starts while the bridge builds its world
        launcher.wait_line(sim, BRIDGE_READY)
        conf = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])
        session = stack.enter_context(zenoh.open(conf))
        subs = [
            session.declare_subscriber(ns_keys.odom, rec.on_odom),
            session.declare_subscriber(ns_keys.subgoal, rec.on_subgoal),
            session.declare_subscriber(ns_keys.cmd_wheels, rec.on_command),
            session.declare_subscriber(ns_keys.diagnostics, rec.on_diagnostics),
        ]
        # The runtime must be answering scans before the episode starts, or the first goal
        # (and the determinism of lockstep) is lost.
        launcher.wait_for(lambda: rec.commands, "bridge and runtime did not start talking", 60)
        try:
            request = ResetRequest.from_json(
                json.dumps(
                    {
                        "band": list(args.distance),
                        "seed": args.seed,
                        "time_limit_s": args.time_limit,
                    }
                )
            )
            reply = reset_episode(session, request)
        except EpisodeQueryError as exc:
            raise RuntimeError(f"the bridge refused the episode: {exc}") from exc
        with rec.lock:
            rec.recording, rec.commands = True, 0
            rec.trajectory, rec.subgoals = [tuple(reply.start[:2])], []
        t0 = time.monotonic()
        bar = tqdm(total=round(args.time_limit), desc="demo", unit="sim s", mininterval=0.5)
        while True:
            status = episode_status(session)
            bar.n = min(round(status.time_s), bar.total)
            left = status.distance_to_goal_m
            left_text = f"{left:.1f} m" if left is not None else "?"
            bar.set_postfix(state=status.state, to_goal=left_text, subgoals=len(rec.subgoals))
            if status.state in ENDED:
                break
            launcher.check("a process died during the episode")
            time.sleep(0.25)
        bar.close()
        wall = time.monotonic() - t0
        for sub in subs:
            sub.undeclare()
    with rec.lock:
        result = {
            "outcome": status.state,
            "world": str(args.world),
            # In the file's own frame for a ROS map or SDF world (its origin applied), else the
            # world's.
            "frame": "map" if has_map_frame(world) else "world",
            "start": map_from_world(world, reply.start).tolist(),
            "goal": map_from_world(world, reply.goal).tolist(),
            "euclidean_m": reply.euclidean_m,
            "geodesic_m": reply.geodesic_m,
            "path_length_m": status.path_length_m,
            "time_s": status.time_s,
            "wall_s": wall,
            "subgoals": [map_from_world(world, s).tolist() for s in rec.subgoals],
            # Commands stamped inside the episode: the bridge keeps stepping after it ends.
            "ll_ticks": sum(
                reply.stamp <= t <= reply.stamp + status.time_s + 1e-6 for t in rec.command_stamps
            ),
            "ll_overruns": rec.ll_overruns,
            "mode": "realtime" if args.realtime else "lockstep",
        }
        trajectory = list(rec.trajectory)
    if args.png:
        import numpy as np

        points = [
            (x, y, "subgoal" if k == 0 else None, "tab:green")
            for k, (x, y) in enumerate(rec.subgoals)
        ]
        points += [(*reply.start[:2], "start", "tab:orange"), (*reply.goal, "goal", "tab:blue")]
        draw_world(
            world,
            args.png,
            trajectories=[(np.asarray(trajectory), "trajectory", "tab:green")],
            points=points,
            title=f"{args.world}: {status.state} after {status.time_s:.1f} s, "
            f"{status.path_length_m:.1f} m",
        )
    return result


def main(argv: list[str] | None = None) -> int:
    return guard("pew-nav demo", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    try:
        result = run_demo(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"pew-nav demo: {exc}", file=sys.stderr)
        return 1
    print(
        f"{result['outcome']}: {result['path_length_m']:.2f} m driven in "
        f"{result['time_s']:.1f} sim s ({result['wall_s']:.1f} s wall, {result['mode']}); "
        f"geodesic {result['geodesic_m']:.2f} m, "
        f"{len(result['subgoals'])} subgoals, {result['ll_ticks']} LL ticks, "
        f"{result['ll_overruns']} overruns"
    )
    if args.png:
        print(f"picture: {args.png}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0

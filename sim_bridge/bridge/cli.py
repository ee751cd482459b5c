"""``pew-nav sim``: run the pybullet robot bridge over zenoh (protocol: docs/bridge.md).

    pew-nav sim --world NAME | --seed N [--ns NS] [--lockstep] [--gui] [--port 7447] [--maps DIR]
                [--zenoh-config FILE] [--zenoh-credentials FILE]
                [--start x,y,yaw --goal x,y | --goal x,y]
                [--physics pybullet|kinematic] [--camera-every-step]

Runs until SIGINT or SIGTERM, then stops the robot and closes its session. Usage errors print
one ``pew-nav sim: error: ...`` line and return 2; a world, task or zenoh session that cannot be
set up returns 1, also with one line and no traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import zenoh

from pew_runtime.cli.args import Parser, UsageError, error, guard
from pew_runtime.wire.transport import BRIDGE_PORT
from sim_bridge.bridge.config import PHYSICS, BridgeConfig
from sim_bridge.bridge.node import Bridge
from sim_bridge.bridge.protocol import DEFAULT_TIME_LIMIT_S
from sim_bridge.worlds.access import MAP_SUFFIXES

PROG = "pew-nav sim"


def _numbers(text: str, sizes: tuple[int, ...], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in sizes:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def _parse_pose(text: str) -> tuple[float, float, float]:
    """``x,y,yaw`` (or ``x,y``, facing +x)."""
    x, y, *yaw = _numbers(text, (2, 3), "x,y[,yaw]")
    return x, y, yaw[0] if yaw else 0.0


def _point(text: str) -> tuple[float, float]:
    x, y = _numbers(text, (2,), "x,y")
    return x, y


def _from_map_frame(
    path: str, start: tuple[float, ...] | None, goal: tuple[float, float]
) -> tuple[tuple[float, ...] | None, tuple[float, float]]:
    """A ROS map's --start/--goal are in the map's frame (as RViz shows them), an SDF world's in
    the SDF world's frame: to pew-nav's world frame."""
    from sim_bridge.worlds.catalog import load_world
    from sim_bridge.worlds.ros_map import world_from_map

    try:
        world = load_world(path)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from None
    gx, gy = world_from_map(world, goal).tolist()
    if start is None:
        return None, (gx, gy)
    sx, sy, syaw = world_from_map(world, start).tolist()
    return (sx, sy, syaw), (gx, gy)


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Run the pybullet robot bridge over zenoh.")
    world = p.add_mutually_exclusive_group(required=True)
    world.add_argument(
        "--world", help="test world name, seed, ROS map .yaml or Gazebo SDF .world/.sdf path"
    )
    world.add_argument("--seed", type=int, help="generate the world of this seed")
    p.add_argument("--ns", default="robot0", help="key namespace (default robot0)")
    p.add_argument(
        "--lockstep", action="store_true", help="advance one control period per answered scan"
    )
    p.add_argument("--gui", action="store_true", help="open the pybullet GUI")
    p.add_argument("--port", type=int, default=BRIDGE_PORT, help="listen on 127.0.0.1:PORT")
    p.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config (wins over ours)")
    p.add_argument(
        "--zenoh-credentials",
        metavar="FILE",
        help="the bridge's zenoh login, one line user:password (configs/zenoh-secure.json5)",
    )
    p.add_argument(
        "--maps",
        action="append",
        default=[],
        metavar="DIR",
        help="a directory whose ROS map and SDF world files a sim/reset may name (repeat); "
        "without it a reset "
        "may name only test worlds and seeds",
    )
    p.add_argument("--start", type=_parse_pose, help="episode start pose (with --goal)")
    p.add_argument("--goal", type=_point, help="start an episode to this goal")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT_S, help="sim s")
    p.add_argument(
        "--record", type=Path, metavar="BAG", help="record every topic to a new rosbag2 bag"
    )
    p.add_argument("--cmd-timeout", type=float, default=0.5, help="wall s without a command")
    p.add_argument("--lockstep-timeout", type=float, default=1.0, help="wall s for an answer")
    p.add_argument("--odom-noise", type=float, default=0.0, help="odometry noise std")
    p.add_argument(
        "--physics",
        choices=PHYSICS,
        default="pybullet",
        help="pybullet dynamics (default) or the training env's kinematics, grid lidar, "
        "ray-cast camera and collision; see docs/bridge.md",
    )
    p.add_argument(
        "--camera-every-step",
        action="store_true",
        help="lockstep: publish the camera every control period, not at the camera rate",
    )
    return p


def _config(args: argparse.Namespace) -> BridgeConfig:
    if args.start is not None and args.goal is None:
        raise UsageError("--start needs --goal")
    if args.camera_every_step and not args.lockstep:
        raise UsageError("--camera-every-step needs --lockstep")
    if not 0 < args.port < 65536:
        raise UsageError(f"--port must be 1-65535, got {args.port}")
    start, goal = args.start, args.goal
    if args.world and args.world.lower().endswith(MAP_SUFFIXES) and goal is not None:
        start, goal = _from_map_frame(args.world, start, goal)
    try:
        return BridgeConfig(
            world=args.seed if args.seed is not None else args.world,
            ns=args.ns,
            port=args.port,
            zenoh_config_file=args.zenoh_config,
            zenoh_credentials_file=args.zenoh_credentials,
            lockstep=args.lockstep,
            gui=args.gui,
            start=start,
            goal=goal,
            time_limit_s=args.time_limit,
            cmd_timeout_s=args.cmd_timeout,
            lockstep_timeout_s=args.lockstep_timeout,
            odom_noise=args.odom_noise,
            physics=args.physics,
            camera_every_step=args.camera_every_step,
            maps=tuple(args.maps),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None


@contextlib.contextmanager
def _recording(path: Path | None, config: BridgeConfig) -> Iterator[None]:
    """``--record``: a peer session on the bridge's port writes every stack topic to a bag."""
    if path is None:
        yield
        return
    from pew_runtime.wire.bag import BagRecorder, stack_topics
    from pew_runtime.wire.topics import keys
    from pew_runtime.wire.transport import open_session, zenoh_config

    topics = stack_topics(keys(config.ns), None)
    extra = {"recorded_by": PROG, "namespace": config.ns}
    connect = [f"tcp/127.0.0.1:{config.port}"]
    if config.zenoh_credentials_file is None:
        conf = zenoh_config(connect=connect)
    else:  # a secured bridge is the router: the recorder logs in as its client, listens nowhere
        conf = zenoh_config("client", [], connect, credentials_file=config.zenoh_credentials_file)
    with (
        open_session(conf) as session,
        BagRecorder(session, path, topics, extra),
    ):
        yield


@contextlib.contextmanager
def _stop_on_signals(bridge: Bridge) -> Iterator[None]:
    """SIGINT/SIGTERM end the loop; the handler only flips a flag (no locks in a handler)."""
    handler = lambda signum, frame: bridge.request_stop()  # noqa: E731
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    config = _config(args)
    if args.record is not None and (args.record.exists() or not args.record.parent.is_dir()):
        raise UsageError(f"--record {args.record}: must be a new directory in an existing one")
    try:
        bridge = Bridge(config)
    except (ValueError, OSError) as exc:
        error(PROG, exc)
        return 1
    try:
        with _stop_on_signals(bridge), bridge:
            mode = f"{config.mode.value}, {config.physics} physics"
            print(
                f"{PROG}: world {bridge.world.name}, {mode}, namespace {config.ns!r}, "
                f"listening on tcp/127.0.0.1:{config.port}",
                file=sys.stderr,
                flush=True,
            )
            with _recording(args.record, config):
                bridge.run()
    except zenoh.ZError as exc:
        error(PROG, f"zenoh: {exc}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

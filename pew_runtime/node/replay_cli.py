"""``pew-nav replay``: feed a recorded bag's inputs to the runtime in lockstep, compare commands.

    pew-nav replay BAG --models DIR [--json F]

``BAG`` is a directory written by ``pew-nav run|sim|demo --record``. The runtime is built from
the recording's own spec and the settings of its config that decide commands
(``pew_nav.json`` in the bag; :data:`REPLAYED_SETTINGS`) with ``sim.enabled`` on, in this process
and without zenoh: every recorded scan, image, odometry, goal, clock and TF message
is offered in the recorded order, and after each scan one lockstep step runs (PEW and HL if due,
then the LL), exactly as ``pew-nav run --sim-time`` does. Odometry and images stamped no later
than a scan but recorded just after it (they can overtake each other on the wire) are offered
before that scan's step, as the lockstep runtime waits for them.

A bag is data from elsewhere: of its recorded config only the settings in
:data:`REPLAYED_SETTINGS` are taken (numbers, switches and frame names that decide the commands;
none names a file, a CPU, an endpoint or a topic, or changes what is written where), each
checked as ``pew-nav run`` checks it; every other recorded value is left at its default and
named in the JSON's ``ignored_settings`` (the ones that differ from the default).

Each recorded ``cmd_wheels`` that answered a scan is paired with the replay's answer to the same
scan stamp. The JSON (stdout, and ``--json F``)::

    {"commands": N, "matched": M, "max_abs_diff": D, "missing": K, ...}

``matched`` counts answers equal to the bit (``left`` and ``right`` as recorded), ``max_abs_diff``
is the largest wheel-speed difference in rad/s, ``missing`` the recorded answers the replay did
not produce. A lockstep recording (``pew-nav demo``, ``pew-nav run --sim-time --record``)
replays bit-exact: ``max_abs_diff`` 0 and ``matched == commands``. A real-time recording replays
too, but its decisions came at other instants, so expect differences.

Exit status: 0 when every command matched, 1 when some differ (the JSON says how), 2 for a bad
command line or a bag that cannot be read.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pew_runtime.cli.args import Parser, error, guard
from pew_runtime.contract.models import ModelError, load_model_set
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec, SpecError
from pew_runtime.node.config import ConfigError, RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import MonotonicClock
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.bag import BagError, BagMessage, read_bag
from pew_runtime.wire.codec import decode
from pew_runtime.wire.types import (
    Clock,
    DecodeError,
    GoalPose,
    Image,
    Message,
    Odometry,
    Scan,
    WheelCommand,
)

PROG = "pew-nav replay"
# What a replay takes from a recording's config: the settings that decide the commands. Not
# here, so never taken from a bag: spec_file, loops.ll_trace_file (paths), loops.cpus /
# pew_cpus / gil_switch_interval_s (this process), models.* (the --models given here), zenoh.*,
# topics.* and navigation.cmd_* (endpoints, keys and outputs), sim.* (set by the replay).
MAX_NAME_CHARS, MAX_IGNORED_NAMES = 100, 50  # of the ignored settings a replay reports
REPLAYED_SETTINGS: dict[str, frozenset[str]] = {
    "": frozenset({"namespace"}),
    "loops": frozenset({"pew_rate_hz", "hl_rate_hz"}),
    "watchdog": frozenset(
        {"scan_timeout_s", "odom_timeout_s", "image_timeout_s", "stall_timeout_s", "long_timeouts"}
    ),
    "navigation": frozenset(
        {
            "pew_max_age_s",
            "contact_distance_m",
            "odom_frame",
            "controller",
            "shield",
            "no_turn_back",
            "decisions",
        }
    ),
    "sensors": frozenset({"adapt", "mount", "lidar_x", "lidar_y", "lidar_yaw"}),
    "tf": frozenset({"enabled", "buffer_s", "base_frame"}),
    "dwa": frozenset(
        {
            "wheel_accel",
            "wheel_samples",
            "horizon_s",
            "step_s",
            "margin",
            "clearance_cap",
            "heading",
            "progress",
            "clearance",
            "speed",
            "sector_points",
        }
    ),
}
STREAM_ROLES = {"scan": Scan, "image": Image, "odom": Odometry, "goal": GoalPose, "clock": Clock}
LOOKAHEAD_ROLES = ("odom", "image")  # what a lockstep step waits for after its scan
# How far past a scan the replay looks for them: a recording has a few odometry messages and
# at most an image between two scans.
LOOKAHEAD_MESSAGES, LOOKAHEAD_BYTES = 1000, 64 << 20
_EPS_S = 1e-6


class _Outputs:
    """The replayed runtime's wheel commands, kept in order (its other outputs are dropped)."""

    def __init__(self) -> None:
        self.commands: list[WheelCommand] = []

    def put(self, topic: str, msg: Message) -> None:
        if topic == "cmd_wheels" and isinstance(msg, WheelCommand):
            self.commands.append(msg)

    def close(self) -> None:
        pass


def _stamp(message: BagMessage) -> float | None:
    kind = STREAM_ROLES.get(message.role)
    if kind is None:
        return None
    try:
        return float(decode(kind, message.payload).stamp)
    except DecodeError:
        return None


def replayed_config(recorded: Any) -> tuple[RuntimeConfig, list[str]]:
    """The config a replay runs: :data:`REPLAYED_SETTINGS` taken from ``recorded`` (a
    recording's ``runtime_config``), everything else the default; and the dotted names of the
    recorded settings left out whose value differs from the default."""
    if not isinstance(recorded, dict):
        raise ConfigError(f"runtime_config must be a table, got {type(recorded).__name__}")
    default = RuntimeConfig().to_dict()
    taken: dict[str, Any] = {}
    ignored: list[str] = []
    for key, value in recorded.items():
        if isinstance(default.get(key), dict) and isinstance(value, dict):
            allowed = REPLAYED_SETTINGS.get(key, frozenset())
            section = {k: v for k, v in value.items() if k in allowed}
            if section:
                taken[key] = section
            ignored += [
                f"{key}.{k}"
                for k, v in value.items()
                if k not in allowed and v != default[key].get(k)
            ]
        elif key in REPLAYED_SETTINGS[""]:
            taken[key] = value
        elif value != default.get(key):
            ignored.append(str(key))
    # names from the file: bounded, as anything else read from it
    names = sorted(name[:MAX_NAME_CHARS] for name in ignored)
    return RuntimeConfig.from_dict(taken), names[:MAX_IGNORED_NAMES]


def _look_ahead(ahead: deque[list[Any]], source: Iterator[BagMessage]) -> Iterator[list[Any]]:
    """The entries after the current scan up to the next scan: those already in ``ahead``,
    then more pulled from ``source`` into it, until a scan, the end, or the look-ahead's
    bounds (a bag without a next scan is not read whole into memory)."""
    held = sum(len(entry[0].payload) for entry in ahead)
    i = 0
    while True:
        if i == len(ahead):
            if len(ahead) >= LOOKAHEAD_MESSAGES or held >= LOOKAHEAD_BYTES:
                return
            later = next(source, None)
            if later is None:
                return
            ahead.append([later, False])
            held += len(later.payload)
        entry = ahead[i]
        i += 1
        if entry[0].role == "scan":
            return
        yield entry


def replay_bag(path: str | Path, models_dir: str | Path) -> dict[str, Any]:
    """Replay ``path`` with the models in ``models_dir``; the comparison as a dict."""
    # the same role choice and safety layer as pew-nav run
    from pew_runtime.node.run_cli import model_roles, with_safety_layer

    sidecar, messages = read_bag(path)
    try:
        # A bag the runtime recorded carries its config and spec; one the bridge recorded
        # (pew-nav sim --record) only its namespace: then the defaults, as pew-nav run has.
        ignored: list[str] = []
        if "runtime_config" in sidecar:
            cfg, ignored = replayed_config(sidecar["runtime_config"])
        else:
            cfg, _ = replayed_config({"namespace": sidecar.get("namespace", "robot0")})
        spec = Spec.from_json(sidecar["spec"]) if "spec" in sidecar else DEFAULT_SPEC
    except (ConfigError, SpecError) as exc:
        raise BagError(f"{path}: its recorded config or spec is refused: {exc}") from exc
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, enabled=True))
    models = load_model_set(
        Path(models_dir), spec, model_roles(Path(models_dir), cfg.sensors.camera), threads=1
    )
    models = with_safety_layer(models, spec, cfg)
    clock = MonotonicClock()
    inputs = Inputs.create(spec, cfg, clock)
    outputs = _Outputs()
    rt = Runtime(models, inputs, outputs, spec, cfg, clock=clock)
    streams = inputs.streams()

    def offer(message: BagMessage) -> None:
        if message.role in streams:
            streams[message.role].offer_bytes(message.payload)
        elif message.role in ("tf", "tf_static") and inputs.tf is not None:
            inputs.tf.offer_bytes(message.payload, message.role == "tf_static")

    recorded: list[WheelCommand] = []
    try:
        steps = _feed(rt, messages, offer, recorded)
    finally:
        rt.stop()
    result = {"bag": str(path), "steps": steps, **compare(recorded, outputs.commands)}
    return {**result, "ignored_settings": ignored}


def _feed(
    rt: Runtime,
    source: Iterator[BagMessage],
    offer: Callable[[BagMessage], None],
    recorded: list[WheelCommand],
) -> int:
    """Offer every message of ``source`` in order, one lockstep step after each scan, and
    collect the recorded commands in ``recorded``; the number of steps. Messages are
    streamed: only the look-ahead after a scan is held ([message, fed] entries)."""
    inputs = (*rt.inputs.streams(), "tf", "tf_static")
    ahead: deque[list[Any]] = deque()
    steps = 0
    while True:
        if ahead:
            message, fed = ahead.popleft()
        else:
            message, fed = next(source, None), False
            if message is None:
                break
        if message.role == "cmd_wheels":
            try:
                recorded.append(decode(WheelCommand, message.payload))
            except DecodeError:
                pass
            continue
        if fed or message.role not in inputs:
            continue
        offer(message)
        if message.role != "scan":
            continue
        stamp = _stamp(message)
        if stamp is not None:
            for entry in _look_ahead(ahead, source):
                later = entry[0]
                if later.role in LOOKAHEAD_ROLES and not entry[1]:
                    later_stamp = _stamp(later)
                    if later_stamp is not None and later_stamp <= stamp + _EPS_S:
                        offer(later)
                        entry[1] = True
        rt.sim_step(wait_s=0.0)
        steps += 1
    return steps


def compare(recorded: list[WheelCommand], replayed: list[WheelCommand]) -> dict[str, Any]:
    """Pair each stamp's first recorded command (the scan's answer) with the replay's."""
    first: dict[float, WheelCommand] = {}
    for cmd in replayed:
        first.setdefault(cmd.stamp, cmd)
    seen: set[float] = set()
    commands = matched = missing = 0
    max_diff = 0.0
    for cmd in recorded:
        if cmd.stamp in seen:
            continue  # a later zero for the same stamp (a stop): not a scan's answer
        seen.add(cmd.stamp)
        commands += 1
        other = first.get(cmd.stamp)
        if other is None:
            missing += 1
            continue
        diff = max(abs(cmd.left - other.left), abs(cmd.right - other.right))
        max_diff = max(max_diff, diff) if math.isfinite(diff) else math.inf
        matched += cmd.left == other.left and cmd.right == other.right
    return {
        "commands": commands,
        "matched": matched,
        "max_abs_diff": max_diff,
        "missing": missing,
        "replayed_commands": len(replayed),
    }


def main(argv: list[str] | None = None) -> int:
    return guard(PROG, lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    p = Parser(prog=PROG, description="Replay a recorded bag in lockstep.")
    p.add_argument("bag", type=Path, help="bag directory written by --record")
    p.add_argument("--models", type=Path, required=True, help="model directory (pew-nav export)")
    p.add_argument("--json", type=Path, metavar="F", help="also write the result here")
    args = p.parse_args(argv)
    try:
        result = replay_bag(args.bag, args.models)
    except (BagError, ModelError) as exc:
        error(PROG, exc)
        return 2
    if result["ignored_settings"]:
        names = ", ".join(result["ignored_settings"])
        print(f"{PROG}: note: settings of the recording not replayed: {names}", file=sys.stderr)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        try:
            args.json.write_text(text + "\n")
        except OSError as exc:
            error(PROG, f"cannot write {args.json}: {exc.strerror}")
            return 2
    return 0 if result["matched"] == result["commands"] and not result["missing"] else 1


if __name__ == "__main__":
    sys.exit(main())

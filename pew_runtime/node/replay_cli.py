"""``pew-nav replay``: feed a recorded bag's inputs to the runtime in lockstep, compare commands.

    pew-nav replay BAG --models DIR [--json F]

``BAG`` is a directory written by ``pew-nav run|sim|demo --record``. The runtime is built from
the recording's own config and spec (``pew_nav.json`` in the bag) with ``sim.enabled`` on, in
this process and without zenoh: every recorded scan, image, odometry, goal, clock and TF message
is offered in the recorded order, and after each scan one lockstep step runs (PEW and HL if due,
then the LL), exactly as ``pew-nav run --sim-time`` does. Odometry and images stamped no later
than a scan but recorded just after it (they can overtake each other on the wire) are offered
before that scan's step, as the lockstep runtime waits for them.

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
STREAM_ROLES = {"scan": Scan, "image": Image, "odom": Odometry, "goal": GoalPose, "clock": Clock}
LOOKAHEAD_ROLES = ("odom", "image")  # what a lockstep step waits for after its scan
_EPS_S = 1e-6


class _Outputs:
    """What the replayed runtime publishes, kept in order."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, Message]] = []

    def put(self, topic: str, msg: Message) -> None:
        self.sent.append((topic, msg))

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


def replay_bag(path: str | Path, models_dir: str | Path) -> dict[str, Any]:
    """Replay ``path`` with the models in ``models_dir``; the comparison as a dict."""
    # the same role choice and safety layer as pew-nav run
    from pew_runtime.node.run_cli import model_roles, with_safety_layer

    sidecar, messages = read_bag(path)
    try:
        # A bag the runtime recorded carries its config and spec; one the bridge recorded
        # (pew-nav sim --record) only its namespace: then the defaults, as pew-nav run has.
        if "runtime_config" in sidecar:
            cfg = RuntimeConfig.from_dict(sidecar["runtime_config"])
        else:
            cfg = RuntimeConfig(namespace=sidecar.get("namespace", "robot0"))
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
    items = list(messages)
    fed = [False] * len(items)
    steps = 0
    for i, message in enumerate(items):
        if message.role == "cmd_wheels":
            try:
                recorded.append(decode(WheelCommand, message.payload))
            except DecodeError:
                pass
            continue
        if fed[i] or message.role not in (*streams, "tf", "tf_static"):
            continue
        offer(message)
        if message.role != "scan":
            continue
        stamp = _stamp(message)
        if stamp is not None:
            for j in range(i + 1, len(items)):
                later = items[j]
                if later.role == "scan":
                    break
                if later.role in LOOKAHEAD_ROLES and not fed[j]:
                    later_stamp = _stamp(later)
                    if later_stamp is not None and later_stamp <= stamp + _EPS_S:
                        offer(later)
                        fed[j] = True
        rt.sim_step(wait_s=0.0)
        steps += 1
    rt.stop()
    replayed = [m for topic, m in outputs.sent if topic == "cmd_wheels"]
    return {"bag": str(path), "steps": steps, **compare(recorded, replayed)}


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

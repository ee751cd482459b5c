"""Helpers shared by the test modules (import them from here, never from another test module).

Fixtures live in ``conftest.py``; this module holds plain names: the spec and an open room,
:func:`wait_until`, a recorder and a fake robot on zenoh, stub models and an in-memory runtime
under a fake clock, sample messages, ROS map files, and the bridge and runtime as processes.
Nothing here imports torch or pybullet, so the runtime's tests run on the base install.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs
from pew_runtime.node.loops import FakeClock
from pew_runtime.node.runtime import Runtime
from pew_runtime.wire.codec import decode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import LatestValue, Publisher
from pew_runtime.wire.types import (
    Clock,
    CompressedImage,
    DiagnosticLevel,
    Diagnostics,
    DiagnosticStatus,
    GoalPose,
    Image,
    Message,
    Odometry,
    PewValues,
    Scan,
    Subgoal,
    TFMessage,
    Transform,
    Twist,
    TwistStamped,
    WheelCommand,
)
from sim_bridge.stack.launch import Child, Launcher, pew_nav

REPO = Path(__file__).resolve().parent.parent

SPEC = DEFAULT_SPEC
OPEN_ROOM = np.full(SPEC.lidar.beams, 3.0, dtype=np.float32)  # walls 3 m away all round


def wait_until(predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
    """Whether ``predicate`` came true within ``timeout`` s (polled every 10 ms); callers
    ``assert`` it, with a message where the predicate does not say what was awaited."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def runtime_config(port: int, ns: str, **sections: Any) -> RuntimeConfig:
    cfg = RuntimeConfig(namespace=ns)
    cfg = dataclasses.replace(
        cfg, zenoh=dataclasses.replace(cfg.zenoh, connect=(f"tcp/127.0.0.1:{port}",))
    )
    return dataclasses.replace(cfg, **sections)


class Recorder:
    """Every message on some keys, decoded, with its arrival time."""

    def __init__(self, session: zenoh.Session, topics: dict[str, tuple[str, type]]) -> None:
        self.got: dict[str, list[tuple[float, Any]]] = {name: [] for name in topics}
        self._lock = threading.Lock()
        self._subs = []
        for name, (key, kind) in topics.items():

            def on_sample(sample: zenoh.Sample, name: str = name, kind: type = kind) -> None:
                msg = decode(kind, sample.payload.to_bytes())
                with self._lock:
                    self.got[name].append((time.monotonic(), msg))

            self._subs.append(session.declare_subscriber(key, on_sample))

    def __getitem__(self, name: str) -> list[tuple[float, Any]]:
        with self._lock:
            return list(self.got[name])


class FakeRobot:
    """Publishes scans (10 Hz), odometry (50 Hz) and images (5 Hz) like a robot, and drives a
    kinematic unicycle with the wheel commands it receives."""

    def __init__(self, session: zenoh.Session, ns: str, spec: Spec = SPEC) -> None:
        k = keys(ns)
        self.spec = spec
        self.pubs = {
            n: Publisher(session, getattr(k, n)) for n in ("scan", "odom", "image", "goal")
        }
        self.cmd = LatestValue(session, k.cmd_wheels, WheelCommand)
        self.pose = np.zeros(3)
        self.scans = True  # publish scans at all
        self.scan_fn: Callable[[float], Message | bytes] = lambda t: Scan.for_spec(
            t, OPEN_ROOM, spec
        )
        self.image_fn: Callable[[float], Message | bytes] = lambda t: Image(
            t, np.full((spec.camera.height, spec.camera.width, 3), 90, np.uint8)
        )
        self.scan_times: list[tuple[float, float]] = []  # (stamp, publish time)
        self.ticks = 0  # control periods published, each one whole
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def put(self, name: str, msg: Message | bytes) -> None:
        pub = self.pubs[name]
        pub.put_bytes(msg) if isinstance(msg, bytes) else pub.put(msg)

    def goal(self, x: float, y: float) -> None:
        # Sent three times with one stamp, as the sim bridge repeats goals: a copy that races a
        # subscription still being declared is not lost, and repeats are not new goals.
        goal = GoalPose(stamp=time.time(), x=x, y=y)
        for _ in range(3):
            self.put("goal", goal)
            time.sleep(0.03)  # spaced in real time, as the bridge spaces them

    def _run(self) -> None:
        dt, k, t0 = 0.02, 0, time.monotonic()
        while not self._stop.wait(max(0.0, t0 + k * dt - time.monotonic())):
            latest = self.cmd.latest()
            wheels = np.array(latest.value.velocity if latest else (0.0, 0.0))
            v, w = wheels_to_body(wheels, self.spec)
            x, y, yaw = self.pose
            self.pose = np.array(
                [x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw + w * dt]
            )
            stamp = round(k * dt, 6)
            self.put("odom", Odometry(stamp, *self.pose, vx=float(v), wz=float(w)))
            if k % 5 == 0 and self.scans:
                self.scan_times.append((stamp, time.monotonic()))
                self.put("scan", self.scan_fn(stamp))
            if k % 10 == 0:
                self.put("image", self.image_fn(stamp))
            k += 1
            self.ticks = k

    def wait_ticks(self, n: int, timeout: float = 5.0) -> None:
        """Until ``n`` more periods were published whole: a change to ``scans`` or the message
        functions then holds for everything published since."""
        start = self.ticks
        assert wait_until(lambda: self.ticks >= start + n, timeout), "the fake robot stopped"

    def __enter__(self) -> FakeRobot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2)


OUT_TOPICS = {
    "cmd_wheels": WheelCommand,
    "subgoal": Subgoal,
    "pew_values": PewValues,
    "diagnostics": Diagnostics,
}


def recorder(session: zenoh.Session, ns: str) -> Recorder:
    k = keys(ns)
    return Recorder(session, {n: (getattr(k, n), kind) for n, kind in OUT_TOPICS.items()})


def nonzero(cmd: WheelCommand) -> bool:
    return cmd.left != 0.0 or cmd.right != 0.0


class StubModel:
    def __init__(self, fn: Callable[..., dict[str, np.ndarray]]) -> None:
        self.fn, self.calls = fn, 0

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        self.calls += 1
        return self.fn(**inputs)


def stub_models(action: int = 4) -> dict[str, StubModel]:
    return {
        "pew": StubModel(lambda rgb, occupancy: {"pew": np.full((1, 9, 5), 0.5, np.float32)}),
        "hl": StubModel(lambda obs: {"action": np.array([action]), "q_values": np.zeros((1, 23))}),
        "ll": StubModel(lambda obs: {"wheel_speeds": np.array([[3.0, 3.0]], np.float32)}),
    }


class MemoryOutputs:
    def __init__(self, clock: FakeClock) -> None:
        self.clock, self.sent = clock, []

    def put(self, topic: str, msg: Message) -> None:
        self.sent.append((topic, msg, self.clock.now()))

    def close(self) -> None:
        pass

    def of(self, topic: str) -> list[tuple[Any, float]]:
        return [(m, t) for name, m, t in self.sent if name == topic]


def fake_runtime(
    clock: FakeClock, cfg: RuntimeConfig | None = None
) -> tuple[Runtime, MemoryOutputs]:
    cfg = cfg or RuntimeConfig()
    outputs = MemoryOutputs(clock)
    inputs = Inputs.create(SPEC, cfg, clock)
    return Runtime(stub_models(), inputs, outputs, SPEC, cfg, clock=clock), outputs


# Messages: one of each kind


def sample_messages() -> list[Any]:
    """One of each kind, with values float32/float64 can carry exactly."""
    rng = np.random.default_rng(7)
    ranges = rng.uniform(0.05, 5.6, SPEC.lidar.beams).astype(np.float32)
    ranges[::37] = np.inf  # REP 117 "no return" must survive the wire
    return [
        Scan.for_spec(12.25, ranges, SPEC),
        Image(stamp=3.5, data=rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)),
        Odometry(stamp=4.0, x=1.25, y=-2.5, yaw=0.75, vx=0.3, vy=0.0, wz=-0.4),
        GoalPose(stamp=5.0, x=3.0, y=4.0, yaw=-2.0),
        WheelCommand(stamp=12.25, left=7.5, right=-3.25),
        Twist(vx=0.25, wz=1.5),
        TwistStamped(stamp=9.5, vx=-0.125, wz=0.5),
        TFMessage(
            [
                Transform(10.0, "map", "odom", x=1.5, y=-0.25, yaw=0.5),
                Transform(10.5, "base_link", "base_scan", x=-0.032, z=0.172),
            ]
        ),
        Subgoal(stamp=6.0, x=1.0, y=0.5),
        PewValues(values=rng.random((9, 5), dtype=np.float32)),
        Diagnostics(
            stamp=7.0,
            status=[
                DiagnosticStatus(name="pew_nav/ll", message="ok", values={"rate_hz": "10.0"}),
                DiagnosticStatus(
                    name="pew_nav/watchdog",
                    level=DiagnosticLevel.WARN,
                    message="scan stale",
                    hardware_id="robot0",
                    values={"stale_scans": "3", "state": "stopped"},
                ),
            ],
        ),
        Clock(stamp=8.125),
        CompressedImage(stamp=3.75, data=rng.integers(0, 256, 300, dtype=np.uint8), format="png"),
    ]


SAMPLES = sample_messages()
IDS = [type(m).__name__ for m in SAMPLES]


# ROS map files


def write_pgm(path: Path, image: np.ndarray, *, ascii_: bool = False) -> None:
    rows, cols = image.shape
    if ascii_:
        body = "\n".join(" ".join(str(v) for v in row) for row in image)
        path.write_text(f"P2\n# written by test_world\n{cols} {rows}\n255\n{body}\n")
    else:
        path.write_bytes(f"P5\n# comment\n{cols} {rows}\n255\n".encode() + image.tobytes())


def bordered_map() -> np.ndarray:
    """60 x 50 px at 0.1 m: a 10 px unknown (205) border round a walled, free 40 x 30 room."""
    image = np.full((50, 60), 205, dtype=np.uint8)
    image[10:40, 10:50] = 254
    image[10, 10:50] = image[39, 10:50] = 0
    image[10:40, 10] = image[10:40, 49] = 0
    return image


def write_map(tmp: Path, yaml_text: str, image: np.ndarray | None = None) -> Path:
    write_pgm(tmp / "room.pgm", bordered_map() if image is None else image)
    path = tmp / "room.yaml"
    path.write_text(yaml_text)
    return path


BLOCK_YAML = """\
image: room.pgm
mode: trinary
resolution: 0.1
origin:   # a block list, as some tools write it
  - -3.0
  - 2.5
  - 0.0
negate: false
occupied_thresh: 0.65
free_thresh: 0.196
"""


# The bridge and the runtime as processes (pew-nav sim, pew-nav run with the shipped models)

MODELS = REPO / "models"
WORLD = "1234"  # a generated home: quick to build (the named test worlds are bigger)


def spawn_bridge(launcher: Launcher, port: int, ns: str) -> Child:
    """``pew-nav sim`` on a quick generated home, started by ``launcher``
    (sim_bridge.stack.launch)."""
    args = ["sim", "--seed", WORLD, "--port", str(port), "--ns", ns, "--time-limit", "600"]
    return launcher.start("pew-nav sim", pew_nav(*args), cwd=REPO)


def spawn_runtime(launcher: Launcher, port: int, ns: str) -> Child:
    """``pew-nav run`` with the shipped models, connected to a bridge on ``port``."""
    args = ["run", "--models", str(MODELS), "--connect", f"tcp/127.0.0.1:{port}", "--ns", ns]
    return launcher.start("pew-nav run", pew_nav(*args), cwd=REPO)

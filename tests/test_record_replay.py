"""Record (rosbag2 directory: metadata.yaml + MCAP with message definitions) and bit-exact
lockstep replay: a recorded demo replayed in this process gives the very same commands."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from helpers import OPEN_ROOM, FakeRobot, nonzero, recorder, wait_until
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node import replay_cli
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.wire.bag import BagError, BagRecorder, stack_topics
from pew_runtime.wire.codec import encode
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    Publisher,
    bridge_listen,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import Scan, WheelCommand
from sim_bridge.bridge import cli as bridge_cli
from sim_bridge.stack.demo import main as demo_main
from sim_bridge.stack.launch import Launcher

pytestmark = pytest.mark.timeout(180)
MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    bag = out / "bag"
    argv = ["--world", "test-b", "--distance", "2-3", "--seed", "0", "--models", str(MODELS)]
    argv += ["--time-limit", "15", "--png", str(out / "d.png"), "--json", str(out / "d.json")]
    assert demo_main([*argv, "--record", str(bag)]) == 0
    return bag


def test_the_bag_is_a_rosbag2_mcap_with_definitions_embedded(demo_bag: Path) -> None:
    files = sorted(p.name for p in demo_bag.iterdir())
    assert files == ["bag.mcap", "metadata.yaml", "pew_nav.json"]
    meta = (demo_bag / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "RIHS01_" in meta
    ns = keys("robot0")
    expected = {
        f"/{k}" for k in (ns.scan, ns.image, ns.odom, ns.goal, ns.clock, ns.cmd_wheels, ns.subgoal)
    }
    # mcap-ros2-support decodes every message from the schemas in the file alone.
    topics: dict[str, int] = {}
    with open(demo_bag / "bag.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and schema.data
            if channel.topic == f"/{ns.scan}":  # nested types' definitions come along
                assert b"MSG: std_msgs/Header" in schema.data
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if channel.topic == f"/{ns.cmd_wheels}":
                assert list(decoded.name) == ["wheel_left_joint", "wheel_right_joint"]
    # every scan of the episode is in the bag (how long it runs depends on the shipped policy)
    ticks = json.loads((demo_bag.parent / "d.json").read_text())["ll_ticks"]
    assert ticks >= 30, "a demo episode this short records too little to test"
    assert expected <= set(topics) and topics[f"/{ns.scan}"] >= ticks
    with Reader(demo_bag) as bag:  # and rosbags reads the directory as ros2 bag does
        assert bag.message_count == sum(topics.values())
        offered = {c.topic: c.ext.offered_qos_profiles for c in bag.connections}
    # each topic says the QoS it is offered with: tf_static latched, as robot_state_publisher's
    latched = offered[f"/{ns.tf_static}"]
    assert [(q.durability.name, q.depth) for q in latched] == [("TRANSIENT_LOCAL", 1)]
    assert [q.durability.name for q in offered[f"/{ns.scan}"]] == ["VOLATILE"]


def test_a_recorded_demo_replays_bit_exact(demo_bag: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "replay.json"
    rc = replay_cli.main([str(demo_bag), "--models", str(MODELS), "--json", str(out)])
    result = json.loads(out.read_text())
    assert rc == 0, result
    ticks = json.loads((demo_bag.parent / "d.json").read_text())["ll_ticks"]
    assert result["commands"] >= ticks and result["matched"] == result["commands"]
    assert result["max_abs_diff"] == 0.0 and result["missing"] == 0
    assert json.loads(capsys.readouterr().out) == result


def test_compare_counts_differences() -> None:
    rec = [WheelCommand(0.1, 1.0, 2.0), WheelCommand(0.2, 1.0, 2.0), WheelCommand(0.2, 0.0, 0.0)]
    rep = [WheelCommand(0.1, 1.0, 2.0), WheelCommand(0.2, 1.0, 2.5)]
    got = replay_cli.compare(rec, rep)
    assert (got["commands"], got["matched"], got["missing"]) == (2, 1, 0)
    assert got["max_abs_diff"] == 0.5
    assert replay_cli.compare(rec, rep[:1])["missing"] == 1


def test_replay_refuses_what_is_not_a_recording(tmp_path: Path, capsys) -> None:
    assert replay_cli.main([str(tmp_path), "--models", str(MODELS)]) == 2
    assert "no pew_nav.json" in capsys.readouterr().err


def test_sim_record_writes_what_the_bridge_publishes(tmp_path: Path) -> None:
    port = free_loopback_port()
    bag = tmp_path / "sim_bag"
    config = SimpleNamespace(ns="rec", port=port, zenoh_credentials_file=None)
    k = keys("rec")
    with open_session(zenoh_config(listen=bridge_listen(port), connect=[])) as bridge:
        pub = Publisher(bridge, k.scan)
        with bridge_cli._recording(bag, config):
            scan = Scan.for_spec(1.5, np.full(360, 2.0, np.float32), DEFAULT_SPEC)
            assert wait_until(lambda: any(bag.glob("*.mcap")), 10), "the recorder never started"
            for _ in range(20):
                pub.put(scan)
                time.sleep(0.05)  # a 20 Hz lidar
    sidecar = json.loads((bag / "pew_nav.json").read_text())
    assert sidecar["recorded_by"] == "pew-nav sim" and sidecar["namespace"] == "rec"
    with Reader(bag) as reader:
        scans = [raw for c, _, raw in reader.messages() if c.topic == "/rec/scan"]
    assert scans and bytes(scans[0]) == bytes(scans[-1])


# pew-nav run with a file-size limit (RLIMIT_FSIZE): the bag's first 1 MiB chunk cannot be
# written (EFBIG), exactly what a full disk or a filesystem's size limit does to it.
_LIMITED = (
    "import resource, runpy, sys; "
    "resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1]))); "
    "sys.argv = ['pew-nav', *sys.argv[2:]]; "
    "runpy.run_module('pew_runtime.cli.dispatch', run_name='__main__')"
)
_FSIZE = 256 * 1024  # the sidecar and the child's log fit; the bag's first chunk does not


def _inputs_status(msg):  # the runtime's "inputs" diagnostics status
    return next(s for s in msg.status if s.name.endswith("inputs"))


def test_a_bag_that_cannot_grow_stops_recording_not_control(tmp_path: Path) -> None:
    port, ns = free_loopback_port(), "rec_full"
    cfg = tmp_path / "dwa.toml"  # the classical controller: no model to load, drives at once
    cfg.write_text('[navigation]\ncontroller = "dwa"\n')
    bag = tmp_path / "bag"
    argv = [sys.executable, "-c", _LIMITED, str(_FSIZE), "run", "--config", str(cfg)]
    argv += ["--connect", f"tcp/127.0.0.1:{port}", "--ns", ns, "--record", str(bag)]
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    with Launcher() as launcher, open_session(conf) as session:
        listen = recorder(session, ns)
        with FakeRobot(session, ns) as robot:
            runtime = launcher.start("pew-nav run", argv)
            launcher.wait_for(lambda: listen["cmd_wheels"], "the runtime never commanded", 60)
            robot.goal(2.0, 0.0)
            launcher.wait_for(
                lambda: any(nonzero(c) for _, c in listen["cmd_wheels"]), "never drove", 20
            )
            # 400 KB camera frames (junk to the runtime, counted invalid) fill the bag's
            # first chunk within a second; until then the bag is only in memory.
            robot.image_fn = lambda t: bytes(400_000)
            launcher.wait_for(
                lambda: "recording to" in runtime.output(), "the recording never failed", 20
            )
            failed_at = time.monotonic()
            robot.image_fn = lambda t: b"junk"
            # control goes on: fresh scans are taken, the robot keeps driving for 1.5 s
            launcher.wait_for(
                lambda: listen["cmd_wheels"][-1][0] > failed_at + 1.5, "commands stopped", 20
            )
            after = [c for t, c in listen["cmd_wheels"] if t > failed_at + 0.6]
            assert after and all(nonzero(c) for c in after), "the robot stopped"
            launcher.wait_for(
                lambda: any(t > failed_at + 0.2 for t, _ in listen["diagnostics"]),
                "no diagnostics",
                10,
            )
            status = _inputs_status(listen["diagnostics"][-1][1])
            assert status.values["errors"] == "1", status.values
            assert status.values["last_error"].startswith("recording: OSError"), status.values
            assert status.values["scan_valid"] != "0"
            assert launcher.stop(runtime, 15, signal.SIGINT) == 0
        log = runtime.output()  # the launcher's logs go with it
        assert log.count("recording to") == 1 and "Traceback" not in log, log
        assert "File too large" in log and "1 errors" in log, log
        assert len(log) < 5000, "the log grew"


def _crafted_bag(path: Path, runtime_config: dict, ros_distro: str | None = None) -> Path:
    """A bag as pew-nav run writes one, with ``runtime_config`` as its recorded config and a
    few scans and commands."""
    topics = stack_topics(keys("robot0"), None)
    extra = {"recorded_by": "pew-nav run", "runtime_config": runtime_config}
    extra["spec"] = DEFAULT_SPEC.to_json()
    roles = frozenset(t.role for t in topics)
    with open_session(zenoh_config(listen=[], connect=[])) as session:
        with BagRecorder(session, path, topics, extra, tapped=roles, ros_distro=ros_distro) as bag:
            for i in range(5):
                bag.write("scan", encode(Scan.for_spec(0.1 * i, OPEN_ROOM, DEFAULT_SPEC)))
                bag.write("cmd_wheels", encode(WheelCommand(0.1 * i, 0.0, 0.0)))
    return path


def test_replay_takes_no_path_from_a_recordings_config(tmp_path: Path, capsys) -> None:
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    recorded = RuntimeConfig().to_dict()
    recorded["loops"]["ll_trace_file"] = str(victim)  # would be overwritten at the replay's end
    recorded["spec_file"] = "/dev/zero"
    recorded["zenoh"]["config_file"] = "/dev/zero"
    recorded["loops"]["cpus"] = [0]
    recorded["watchdog"]["scan_timeout_s"] = 0.3  # a setting that decides commands: taken
    bag = _crafted_bag(tmp_path / "bag", recorded)
    assert replay_cli.main([str(bag), "--models", str(MODELS)]) in (0, 1)
    assert victim.read_text() == "keep me\n"
    out = capsys.readouterr()
    result = json.loads(out.out)
    assert result["steps"] == 5
    assert {"loops.ll_trace_file", "spec_file", "zenoh.config_file", "loops.cpus"} <= set(
        result["ignored_settings"]
    )
    assert "loops.ll_trace_file" in out.err and "Traceback" not in out.err
    cfg, ignored = replay_cli.replayed_config(recorded)
    assert cfg.loops.ll_trace_file is None and cfg.spec_file is None and cfg.loops.cpus == ()
    assert cfg.zenoh == RuntimeConfig().zenoh
    assert cfg.watchdog.scan_timeout_s == 0.3
    assert "watchdog.scan_timeout_s" not in ignored


def test_a_replayed_setting_is_still_checked(tmp_path: Path, capsys) -> None:
    recorded = {"watchdog": {"scan_timeout_s": -1.0}, "loops": {"x" * 10_000: 1}}
    bag = _crafted_bag(tmp_path / "bag", recorded)
    assert replay_cli.main([str(bag), "--models", str(MODELS)]) == 2
    err = capsys.readouterr().err
    assert "watchdog.scan_timeout_s must be a finite number > 0" in err
    assert len(err) < 1000 and "Traceback" not in err


@pytest.mark.parametrize(
    ("layout", "type_hash", "robot", "distro"),
    [
        ("rmw_zenoh", "rihs01", None, "jazzy"),
        ("rmw_zenoh", "none", None, "humble"),
        ("bridge", "rihs01", "tb3-burger-humble", "humble"),
        ("bridge", "rihs01", None, None),  # nothing says: rosbags' word stays
        ("rmw_zenoh", "auto", None, None),
    ],
)
def test_a_bag_names_the_robots_ros_distro(
    layout: str, type_hash: str, robot: str | None, distro: str | None, tmp_path: Path
) -> None:
    """metadata.yaml's ros_distro is the robot's (from its profile, else from the rmw_zenoh
    type hashes), and every topic keeps its RIHS01 type_description_hash; rosbags and the mcap
    package both still read the bag."""
    from pew_runtime.node.run_cli import bag_ros_distro
    from pew_runtime.wire.ros import TYPESTORE

    cfg = RuntimeConfig.from_dict({"zenoh": {"key_layout": layout, "type_hash": type_hash}})
    assert bag_ros_distro(cfg, robot) == distro
    bag = _crafted_bag(tmp_path / "bag", RuntimeConfig().to_dict(), distro)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["ros_distro"] == (distro or "rosbags")
    topics = [t["topic_metadata"] for t in info["topics_with_message_count"]]
    hashes = {t["name"]: t for t in topics}
    scan = hashes["/robot0/scan"]
    assert scan["type_description_hash"] == TYPESTORE.hash_rihs01("sensor_msgs/msg/LaserScan")
    assert all(t["type_description_hash"].startswith("RIHS01_") for t in hashes.values())
    with Reader(bag) as reader:
        assert sum(1 for c, _, _ in reader.messages() if c.topic == "/robot0/scan") == 5
    with (bag / "bag.mcap").open("rb") as f:
        decoded = [m for _, _, m in make_reader(f).iter_messages(topics=["/robot0/scan"])]
    assert len(decoded) == 5


def test_a_bad_distro_name_is_refused(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="ros_distro must be a distro name"):
        _crafted_bag(tmp_path / "bag", {}, "jazzy\n  evil: 1")

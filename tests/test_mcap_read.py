"""Reading a bag costs what its limits allow: chunks and records bounded before they are
inflated or read, messages streamed (pew_runtime.wire.mcap_read, read_bag, pew-nav replay)."""

from __future__ import annotations

import json
import struct
import sys
import time
import tracemalloc
from pathlib import Path

import pytest
from helpers import OPEN_ROOM
from rosbags.rosbag2 import Reader

from pew_runtime.contract.spec import DEFAULT_SPEC
from pew_runtime.node import replay_cli
from pew_runtime.wire.bag import BagRecorder, read_bag, stack_topics
from pew_runtime.wire.codec import encode
from pew_runtime.wire.mcap_read import MAGIC, MAX_CHUNK_BYTES, McapError, McapMessages
from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import open_session, zenoh_config
from pew_runtime.wire.types import Scan, WheelCommand

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

MODELS = Path(__file__).resolve().parents[1] / "models"
TOPIC = "/robot0/scan"


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _string(text: str) -> bytes:
    return struct.pack("<I", len(text)) + text.encode()


def _channel(channel_id: int = 1, topic: str = TOPIC) -> bytes:
    body = struct.pack("<HH", channel_id, 1) + _string(topic) + _string("cdr")
    return _record(0x04, body + struct.pack("<I", 0))


def _message(data: bytes, channel_id: int = 1, t: int = 1) -> bytes:
    return _record(0x05, struct.pack("<HIQQ", channel_id, 0, t, t) + data)


def _chunk(records: bytes, claimed: int, compression: str = "zstd") -> bytes:
    head = struct.pack("<QQQI", 0, 0, claimed, 0) + _string(compression)
    return _record(0x06, head + struct.pack("<Q", len(records)) + records)


def _mcap(*records: bytes) -> bytes:
    return MAGIC + b"".join(records) + _record(0x0F, struct.pack("<I", 0)) + MAGIC


# One zstd frame of 16 MiB of zeros is 531 bytes; 64 of them inflate to 1 GiB from 34 KB.
_FRAME = zstd.compress(bytes(16 << 20), level=3)
BOMB = _FRAME * 64


def _read_all(path: Path) -> list:
    return list(McapMessages(path))


def _bounded(fn, *args) -> tuple[BaseException, float, int]:
    """What ``fn(*args)`` raised, how long it took, and the peak of Python allocations."""
    tracemalloc.start()
    start = time.monotonic()
    try:
        fn(*args)
    except BaseException as exc:  # the test inspects what came out
        raised = exc
    else:
        raised = AssertionError("nothing raised")
    elapsed = time.monotonic() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return raised, elapsed, peak


def test_a_chunk_that_claims_too_much_is_refused_before_inflating(tmp_path: Path) -> None:
    path = tmp_path / "claims.mcap"
    path.write_bytes(_mcap(_channel(), _chunk(BOMB, claimed=1 << 30)))
    raised, elapsed, peak = _bounded(_read_all, path)
    assert isinstance(raised, McapError), raised
    assert f"a chunk of {1 << 30} bytes uncompressed, more than the {MAX_CHUNK_BYTES}" in str(
        raised
    )
    assert elapsed < 1.0 and peak < 4 << 20


def test_a_zstd_bomb_is_refused_at_the_first_byte_past_its_claim(tmp_path: Path) -> None:
    # A real message, then zeros: the chunk claims 1 kB, its data inflate to 1 GiB.
    records = _channel() + _message(b"scan")
    path = tmp_path / "bomb.mcap"
    payload = zstd.compress(records) + BOMB
    path.write_bytes(_mcap(_chunk(payload, claimed=len(records) + 1000)))
    assert path.stat().st_size < 60_000
    raised, elapsed, peak = _bounded(_read_all, path)
    assert isinstance(raised, McapError), raised
    assert "opcode 0" in str(raised) or "past" in str(raised), raised
    assert elapsed < 2.0 and peak < 8 << 20, (elapsed, peak)
    # claimed exactly: refused as inflating past its claim, the messages before it yielded
    path.write_bytes(_mcap(_chunk(payload, claimed=len(records))))
    got = []
    with pytest.raises(McapError, match="inflates past its claimed size"):
        for message in McapMessages(path):
            got.append(message)
    assert [(m.topic, m.data) for m in got] == [(TOPIC, b"scan")]


def test_records_are_bounded_before_they_are_read(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    path.write_bytes(_mcap(_channel(), struct.pack("<BQ", 0x05, 1 << 40)))  # 1 TiB message
    with pytest.raises(McapError, match="runs past the file"):
        _read_all(path)
    big = _channel() + _message(bytes(2000))
    path.write_bytes(_mcap(_chunk(zstd.compress(big), claimed=len(big))))
    with pytest.raises(McapError, match="more than the 1000 allowed"):
        list(McapMessages(path, max_record_bytes=1000))
    # a chunk of many empty records: refused by count, in well under a second
    empty = _record(0x80, b"") * 250_000
    path.write_bytes(_mcap(_chunk(zstd.compress(empty), claimed=len(empty))))
    start = time.monotonic()
    with pytest.raises(McapError, match="more than 200000 records in one chunk"):
        _read_all(path)
    assert time.monotonic() - start < 2.0


def _recorded_bag(path: Path) -> Path:
    topics = stack_topics(keys("robot0"), None)
    roles = frozenset(t.role for t in topics)
    extra = {"runtime_config": {}, "spec": DEFAULT_SPEC.to_json()}
    with open_session(zenoh_config(listen=[], connect=[])) as session:
        with BagRecorder(session, path, topics, extra, tapped=roles) as bag:
            for i in range(3000):  # several 1 MiB chunks
                bag.write("scan", encode(Scan.for_spec(0.1 * i, OPEN_ROOM, DEFAULT_SPEC)))
                bag.write("cmd_wheels", encode(WheelCommand(0.1 * i, 1.0, 1.0)))
    return path


def test_the_reader_yields_what_rosbags_reads(tmp_path: Path) -> None:
    bag = _recorded_bag(tmp_path / "bag")
    with Reader(bag) as reader:
        expected = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    _, messages = read_bag(bag)
    topic = {role: "/" + getattr(keys("robot0"), role) for role in ("scan", "cmd_wheels")}
    got = [(topic[m.role], m.log_time_ns, m.payload) for m in messages]
    assert len(got) == 6000 and got == expected


def test_replay_of_a_bomb_is_one_error_line(tmp_path: Path, capsys) -> None:
    bag = tmp_path / "bomb"
    bag.mkdir()
    (bag / "pew_nav.json").write_text(
        json.dumps({"topics": [{"role": "scan", "key": "robot0/scan", "type": Scan.ROS_TYPE}]})
    )
    records = _channel() + _message(b"scan")
    payload = zstd.compress(records) + BOMB
    (bag / "bomb.mcap").write_bytes(_mcap(_chunk(payload, claimed=len(records) + 1000)))
    start = time.monotonic()
    assert replay_cli.main([str(bag), "--models", str(MODELS)]) == 2
    assert time.monotonic() - start < 20  # the models' load included
    err = capsys.readouterr().err
    assert err.startswith("pew-nav replay: error: cannot read the bag:") and err.count("\n") == 1

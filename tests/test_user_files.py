"""Files a user names are read as data: a regular file under a size limit, else one clear
error (pew_runtime.cli.files, and every reader of a config, spec, manifest, zenoh config, bag
sidecar or map that goes through it)."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from pew_runtime.cli.files import UserFileError, read_user_bytes, read_user_text
from pew_runtime.contract.models import ModelError, read_manifest
from pew_runtime.node.config import ConfigError, RuntimeConfig, load_config
from pew_runtime.wire.bag import BagError, read_bag
from pew_runtime.wire.transport import zenoh_config
from sim_bridge.worlds.ros_map import load_ros_map


def test_a_regular_file_within_the_limit_is_read_whole(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes(b"x" * 1000)
    assert read_user_bytes(path, limit=1000) == b"x" * 1000
    assert read_user_text(path) == "x" * 1000


@pytest.mark.parametrize(
    ("make", "kind"),
    [
        (lambda tmp: Path("/dev/zero"), "a character device"),
        (lambda tmp: tmp, "a directory"),
        (lambda tmp: (os.mkfifo(tmp / "f"), tmp / "f")[1], "a FIFO"),
    ],
)
def test_anything_but_a_regular_file_is_refused_at_once(tmp_path: Path, make, kind) -> None:
    path = make(tmp_path)
    # in a thread: a FIFO opened without O_NONBLOCK would wait for a writer for good
    got: list[BaseException] = []
    reader = threading.Thread(target=lambda: got.append(_raised(read_user_bytes, path)))
    reader.start()
    reader.join(5)
    assert not reader.is_alive(), f"reading {path} blocked"
    assert isinstance(got[0], UserFileError) and str(got[0]) == f"is not a regular file ({kind})"


def _raised(fn, *args) -> BaseException | None:
    try:
        fn(*args)
    except BaseException as exc:  # the test inspects what came out
        return exc
    return None


def test_a_file_over_the_limit_is_refused_before_it_is_read(tmp_path: Path) -> None:
    path = tmp_path / "big.toml"
    path.write_bytes(b"#" * 3000)
    with pytest.raises(UserFileError, match="is 3000 bytes, more than the 2048 bytes allowed"):
        read_user_bytes(path, limit=2048)
    big = tmp_path / "huge.json"
    with open(big, "wb") as fh:  # sparse: 8 GiB claimed, nothing held
        fh.truncate(8 << 30)
    with pytest.raises(UserFileError, match=r"is 8192\.0 MiB, more than the 1\.0 MiB allowed"):
        read_user_bytes(big)


def test_every_named_file_reader_refuses_dev_zero(tmp_path: Path) -> None:
    zero = "/dev/zero"
    with pytest.raises(ConfigError, match="config /dev/zero is not a regular file"):
        load_config(zero)
    with pytest.raises(ConfigError, match="spec_file /dev/zero is not a regular file"):
        RuntimeConfig(spec_file=zero).spec()
    with pytest.raises(UserFileError, match="is not a regular file"):  # bridge --zenoh-config
        zenoh_config(config_file=zero)
    (tmp_path / "manifest.json").symlink_to(zero)
    with pytest.raises(ModelError, match=r"manifest\.json is not a regular file"):
        read_manifest(tmp_path)
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "pew_nav.json").symlink_to(zero)
    with pytest.raises(BagError, match=r"pew_nav\.json is not a regular file"):
        read_bag(bag)
    with pytest.raises(ValueError, match="ROS map /dev/zero is not a regular file"):
        load_ros_map(zero)
    (tmp_path / "map.yaml").write_text(f"image: {zero}\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(ValueError, match="its image /dev/zero is not a regular file"):
        load_ros_map(tmp_path / "map.yaml")
    (tmp_path / "m.pgm").symlink_to(zero)
    (tmp_path / "map2.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(ValueError, match=r"its image .*m\.pgm is not a regular file"):
        load_ros_map(tmp_path / "map2.yaml")

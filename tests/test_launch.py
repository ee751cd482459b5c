"""``sim_bridge.stack.launch``: readiness on a real signal, a clear error for a child that exits
early,
and no process left behind on any way out (an error, Ctrl-C, SIGTERM, a child deaf to SIGTERM).

The children are small Python scripts (and one zenoh publisher on a free loopback port, never
7447), so these tests take seconds; the bridge and runtime themselves go through the launcher
in test_demo, test_eval_runtime, test_bench and test_reliability_faults.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from helpers import wait_until

from pew_runtime.wire.topics import keys
from pew_runtime.wire.transport import (
    bridge_listen,
    check_network_rule,
    free_loopback_port,
    open_session,
    zenoh_config,
)
from pew_runtime.wire.types import WheelCommand
from sim_bridge.stack.launch import Launcher, LaunchError, Recorder

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parent.parent


def py(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


SLEEPER = py("import time\nwhile True: time.sleep(1)")
DEAF = py(
    """
    import signal, sys, time
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print("deaf", flush=True)
    while True: time.sleep(1)
    """
)


def gone(pid: int) -> bool:
    """No such process (a reaped child, or a zombie's state 'Z' only briefly before reaping)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_ready_line_waits_for_the_line_not_a_fixed_time(tmp_path: Path) -> None:
    slow = py(
        """
        import sys, time
        time.sleep(0.6)
        print("warming up", flush=True)
        print("listening on tcp/127.0.0.1:1", file=sys.stderr, flush=True)
        time.sleep(30)
        """
    )
    with Launcher(tmp_path) as launcher:
        t0 = time.monotonic()
        child = launcher.start("slow", slow, ready_line="listening on tcp/")
        waited = time.monotonic() - t0
        assert child.running() and "listening on tcp/" in child.output()
        assert waited >= 0.6  # it waited for the line (a fixed sleep would not know when)
        assert "warming up" in (tmp_path / "slow-0.log").read_text()  # stdout in the log too
    assert gone(child.pid)


def test_a_child_that_exits_early_is_a_clear_error_with_its_output(tmp_path: Path) -> None:
    crash = py(
        """
        import sys
        print("pew-nav sim: error: unknown world 'nowhere'", file=sys.stderr)
        sys.exit(3)
        """
    )
    with Launcher(tmp_path) as launcher:
        other = launcher.start("helper", SLEEPER)
        with pytest.raises(LaunchError) as info:
            launcher.start("pew-nav sim", crash, ready_line="listening on")
        text = str(info.value)
        assert "pew-nav sim exited with 3" in text and "unknown world 'nowhere'" in text
        assert "did not print 'listening on'" in text
        # wait_for and check see it too, and name it.
        with pytest.raises(LaunchError, match="never answered: pew-nav sim exited with 3"):
            launcher.wait_for(lambda: False, "never answered", 5)
        with pytest.raises(LaunchError, match="died"):
            launcher.check("died")
    assert gone(other.pid)


def test_a_child_that_is_not_ready_in_time_is_named_with_its_output(tmp_path: Path) -> None:
    quiet = py("print('still loading', flush=True)\nimport time\ntime.sleep(30)")
    with Launcher(tmp_path) as launcher:
        child = launcher.start("runtime", quiet)
        with pytest.raises(LaunchError) as info:
            launcher.wait_for(lambda: False, "the runtime never answered a scan", 0.5)
    text = str(info.value)
    assert "the runtime never answered a scan within 0.5 s" in text
    assert "runtime (running): still loading" in text
    assert gone(child.pid)


def test_teardown_on_error_and_sigkill_for_a_child_deaf_to_sigterm(tmp_path: Path) -> None:
    with pytest.raises(ZeroDivisionError), Launcher(tmp_path, stop_timeout_s=0.5) as launcher:
        plain = launcher.start("plain", SLEEPER)
        deaf = launcher.start("deaf", DEAF, ready_line="deaf")
        1 / 0  # noqa: B018 - any error in the block
    assert gone(plain.pid) and gone(deaf.pid)
    assert plain.returncode == -signal.SIGTERM
    assert deaf.returncode == -signal.SIGKILL  # SIGTERM ignored: killed after the timeout


def test_stop_and_kill_one_child_are_not_failures(tmp_path: Path) -> None:
    with Launcher(tmp_path) as launcher:
        a = launcher.start("a", SLEEPER)
        b = launcher.start("b", SLEEPER)
        assert launcher.stop(a) == -signal.SIGTERM
        assert launcher.kill(b) == -signal.SIGKILL
        launcher.check()  # stopped on purpose: no error
        assert launcher.dead() is None


# The parent restores Python's Ctrl-C handler first: a process started from a background job
# (nohup, a CI runner's `cmd &`) inherits SIGINT ignored, and Python then installs no
# KeyboardInterrupt handler, so the signal would never reach the launcher at all.
PARENT = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from sim_bridge.stack.launch import Launcher
with Launcher() as launcher:
    child = launcher.start("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])
    print(child.pid, flush=True)
    time.sleep(60)
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_the_parent_interrupted_leaves_no_child_behind(signum: int) -> None:
    # Its own session, so the signal reaches the parent only, as kill(1) or Ctrl-C in another
    # terminal would (a terminal's Ctrl-C reaches the whole group; the launcher's SIGTERM
    # then finds the child stopping already).
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT], cwd=REPO, stdout=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
        assert not gone(child_pid)
        parent.send_signal(signum)
        parent.wait(15)
        assert wait_until(lambda: gone(child_pid), 5), "the child outlived its launcher"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


PUBLISHER = """
import sys, time
from pew_runtime.wire.topics import keys
from pew_runtime.wire.types import WheelCommand
from pew_runtime.wire.transport import Publisher, open_session, peer_connect, zenoh_config
port = int(sys.argv[1])
with open_session(zenoh_config(connect=peer_connect(port))) as session:
    with Publisher(session, keys("launch_test").cmd_wheels) as pub:
        k = 0
        while True:
            pub.put(WheelCommand(stamp=0.1 * k, left=1.0, right=2.0))
            k += 1
            time.sleep(0.05)
"""


def test_ready_on_a_zenoh_message_and_recorded(tmp_path: Path) -> None:
    port = free_loopback_port()
    conf = zenoh_config(listen=bridge_listen(port), connect=[])
    assert check_network_rule(conf) == []
    key = keys("launch_test").cmd_wheels
    with open_session(conf) as session, Launcher(tmp_path) as launcher:
        rec = Recorder(session, {"cmd_wheels": (key, WheelCommand), "raw": (key, None)})
        child = launcher.start("publisher", [sys.executable, "-c", PUBLISHER, str(port)], cwd=REPO)
        sample = launcher.wait_for_message(session, key, "the publisher never published", 30)
        assert sample.payload.to_bytes()
        launcher.wait_for(lambda: rec.count("cmd_wheels") >= 3, "fewer than 3 recorded", 10)
        got = rec["cmd_wheels"]
        assert all(m.left == 1.0 and m.right == 2.0 for _, m in got)
        assert [t for t, _ in got] == sorted(t for t, _ in got)  # arrival times, in order
        assert isinstance(rec["raw"][0][1], bytes) and rec.undecodable == 0
        rec.close()
    assert gone(child.pid)

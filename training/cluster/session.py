"""One way into Ray for every ``--ray [ADDRESS]`` flag (docs/cluster.md).

``ray_session(address)`` yields the ``ray`` module connected to a cluster and disconnects at the
end:

* ``None`` or ``"local"``: a private single-machine cluster, bound to 127.0.0.1, no dashboard,
  usage stats off, a small object store; it lives as long as the command;
* ``"auto"``, ``"HOST:PORT"`` (a head node's GCS) or ``"ray://HOST:PORT"`` (Ray Client): an
  existing cluster. A TCP probe first, so an unreachable address is one clear line within
  seconds instead of Ray's minute of retries and a traceback;
* a process already connected (a test's cluster, a notebook) keeps its connection: nothing is
  started and nothing is shut down.

``ray`` is imported here, lazily, and only by the ``training.ray_*`` modules through here: it is
an optional extra (``pip install "pew-nav[cluster]"``) and no other code path needs it.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

LOCAL = "local"
LOOPBACK = "127.0.0.1"
# Big enough for a few default-size PEW shards (25 MB each) in flight, small enough for CI.
LOCAL_OBJECT_STORE_BYTES = 200 * 1024 * 1024
PROBE_TIMEOUT_S = 3.0
GCS_PORT, CLIENT_PORT = 6379, 10001  # Ray's defaults for "HOST" without a port


class ClusterError(ValueError):
    """The cluster cannot be used (not installed, unreachable). A ValueError so the CLIs' usual
    handlers print it as one line and exit 2, like any other bad argument."""


def _local_environment() -> None:
    # Ray reads these when it is imported and hands them to the processes it starts. Set, not
    # defaulted: the private cluster is loopback-only and silent whatever the environment says.
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    # On Linux Ray swaps a 127.0.0.1 node address for the host's outward-facing IP (so other
    # machines could join); with multi-node support off it keeps the loopback address.
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"


def import_ray(local: bool = True) -> Any:
    if local:
        _local_environment()
    else:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ClusterError(
            "--ray needs Ray, which is not installed: pip install 'pew-nav[cluster]'"
        ) from None
    return ray


def parse_address(address: str) -> tuple[str, int]:
    """(host, port) that must accept a TCP connection for ``ray.init(address)`` to work."""
    client = address.startswith("ray://")
    rest = address.removeprefix("ray://")
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, str(CLIENT_PORT if client else GCS_PORT)
    if not host or not port.isdigit():
        raise ClusterError(f"bad Ray address {address!r}: expected HOST:PORT or ray://HOST:PORT")
    return host.strip("[]"), int(port)


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    host, port = parse_address(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ClusterError(f"cannot reach the Ray cluster at {address}: {reason}") from None


def start_local(num_cpus: int | None = None, object_store_bytes: int | None = None) -> Any:
    """Start (in this process) the private loopback cluster; returns the ``ray`` module."""
    import logging

    ray = import_ray(local=True)
    # Ray read the variable above when it was imported; imported earlier (by a caller), it has
    # the multi-node default, which this restores for the node this process starts.
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if constants is not None and getattr(constants, "ENABLE_RAY_CLUSTER", False):
        constants.ENABLE_RAY_CLUSTER = False
    ray.init(
        address=LOCAL,
        num_cpus=num_cpus,
        include_dashboard=False,
        _node_ip_address=LOOPBACK,
        object_store_memory=object_store_bytes or LOCAL_OBJECT_STORE_BYTES,
        logging_level=logging.WARNING,
    )
    return ray


@contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator[Any]:
    """``ray`` connected to ``address`` (see the module docstring) for the ``with`` block."""
    local = address in (None, LOCAL)
    ray = import_ray(local=local)
    if not local and address != "auto":
        probe(address)  # even when connected already: a bad address is never silently ignored
    if ray.is_initialized():
        yield ray
        return
    if local:
        start_local(num_cpus)
    else:
        try:
            import logging

            ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, RuntimeError, TimeoutError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ClusterError(f"cannot connect to the Ray cluster at {address}: {first}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def cluster_cpus(ray: Any) -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))

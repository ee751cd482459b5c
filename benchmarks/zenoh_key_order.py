"""Does zenoh keep the publishing order across keys? How often a burst arrives reordered.

    python benchmarks/zenoh_key_order.py [--bursts 2000] [--hogs 2]

One session (the bridge) publishes, back to back, one message on each of ``odom``,
``camera/image_raw``, ``goal_pose`` and ``scan`` (the order the bridge publishes one instant
in, at the bridge's sizes); a second session, connected over 127.0.0.1, subscribes to the four
keys with plain callbacks, as the runtime does. The script prints how many bursts reached the
callbacks in another order than they were published. ``--hogs N`` runs N busy processes
beside it (a loaded robot computer). Multicast scouting off, endpoints on 127.0.0.1 only.

It is why a lockstep runtime matches a step's data by stamp and takes a goal from the step
after its stamp (docs/bridge.md, "Order within one instant").
"""

from __future__ import annotations

import argparse
import importlib.metadata
import multiprocessing
import threading
import time

import zenoh

from pew_runtime.wire.transport import free_loopback_port, zenoh_config

# Payload bytes per key, about what the bridge sends (a 64 x 64 rgb8 image, 360 beams).
SIZES = {"odom": 700, "camera/image_raw": 64 * 64 * 3 + 60, "goal_pose": 60, "scan": 1500}


def _spin() -> None:
    while True:
        pass


def reordered_bursts(bursts: int) -> tuple[int, int]:
    """(bursts heard in full, bursts whose keys arrived in another order than published)."""
    port = free_loopback_port()
    heard: dict[int, list[str]] = {}
    lock = threading.Lock()
    done = threading.Event()

    def callback(key: str):
        def on_sample(sample: zenoh.Sample) -> None:
            burst = int.from_bytes(sample.payload.to_bytes()[:4], "little")
            with lock:
                heard.setdefault(burst, []).append(key)
                if sum(len(v) for v in heard.values()) == bursts * len(SIZES):
                    done.set()

        return on_sample

    with (
        zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"], connect=[])) as bridge,
        zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as runtime,
    ):
        subscribers = [runtime.declare_subscriber(key, callback(key)) for key in SIZES]
        publishers = {
            key: bridge.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
            for key in SIZES
        }
        time.sleep(1.0)  # let the subscriptions reach the publishing session
        for burst in range(bursts):
            for key, size in SIZES.items():
                publishers[key].put(burst.to_bytes(4, "little") + bytes(size))
            time.sleep(0.001)
        done.wait(10.0)
        for entity in [*subscribers, *publishers.values()]:
            entity.undeclare()
    order = list(SIZES)
    with lock:
        full = [keys for keys in heard.values() if len(keys) == len(order)]
    return len(full), sum(keys != order for keys in full)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bursts", type=int, default=2000)
    parser.add_argument("--hogs", type=int, default=0, help="busy processes beside it")
    args = parser.parse_args()
    hogs = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(args.hogs)]
    for hog in hogs:
        hog.start()
    try:
        full, reordered = reordered_bursts(args.bursts)
    finally:
        for hog in hogs:
            hog.terminate()
    version = importlib.metadata.version("eclipse-zenoh")
    print(
        f"eclipse-zenoh {version}: {full} of {args.bursts} bursts heard in full, "
        f"{reordered} reached the callbacks in another order than published "
        f"({args.hogs} busy processes beside)"
    )


if __name__ == "__main__":
    main()

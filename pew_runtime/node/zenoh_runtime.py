"""The runtime on zenoh: input streams bound to subscribers, outputs to publishers.

Beside :mod:`pew_runtime.wire.transport` (sessions and publishers): everything the runtime package
needs of zenoh lives here, so :mod:`pew_runtime.node` itself runs on any feed (tests and
replays offer messages to its streams directly). Both key layouts: zenoh-bridge-ros2dds's keys,
and rmw_zenoh's keys with liveliness tokens and attachments (``zenoh.key_layout``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import zenoh
import zenoh.ext as zenoh_ext

from pew_runtime.contract.spec import Spec
from pew_runtime.node.config import RuntimeConfig
from pew_runtime.node.inputs import Inputs, Stream
from pew_runtime.node.loops import MonotonicClock, TimeSource
from pew_runtime.node.runtime import ModelLike, Runtime
from pew_runtime.wire.rmw_zenoh import Graph, discover_type_hashes, rmw_keys, sample_source
from pew_runtime.wire.rmw_zenoh import Node as RmwNode
from pew_runtime.wire.topics import TOPICS, Keys
from pew_runtime.wire.transport import Publisher
from pew_runtime.wire.types import (
    CompressedImage,
    Message,
    TFMessage,
    Twist,
    TwistStamped,
    WheelCommand,
)

OUTPUT_TOPICS = ("cmd_wheels", "cmd_vel", "subgoal", "pew_values", "diagnostics")


class ZenohOutputs:
    """One :class:`~pew_runtime.wire.transport.Publisher` per output topic."""

    def __init__(self, session: zenoh.Session, k: Keys, graph: Graph | None = None) -> None:
        attach = graph.attachments if graph is not None else {}
        self._publishers = {
            t: Publisher(session, getattr(k, t), attachment=attach.get(t)) for t in OUTPUT_TOPICS
        }
        self._graph = graph  # rmw_zenoh layout: the liveliness tokens, gone on close

    def put(self, topic: str, msg: Message) -> None:
        self._publishers[topic].put(msg)

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.close()
            except zenoh.ZError:
                pass
        if self._graph is not None:
            self._graph.close()


# What a late joiner asks the latched topics' publishers for: whatever they still cache, and the
# same from any publisher that appears later (a driver restarted after the runtime).
LATE_JOINER_HISTORY = zenoh_ext.HistoryConfig(detect_late_publishers=True)


def subscribe_inputs(inputs: Inputs, session: zenoh.Session, k: Keys) -> None:
    """Feed every stream of ``inputs`` (and its TF buffer) from ``session`` under keys ``k``;
    ``inputs.close()`` undeclares the subscribers."""
    for name, stream in inputs.streams().items():
        if name == "image" and not inputs.camera:
            continue  # sensors.camera = false: no image is awaited, none is taken
        key = getattr(k, name)

        def on_sample(sample: zenoh.Sample, stream: Stream[Any] = stream) -> None:
            stream.offer_bytes(sample.payload.to_bytes(), _source(sample))

        inputs.add_closer(_undeclarer(session.declare_subscriber(key, on_sample)))
    tf = inputs.tf
    if tf is not None:
        tf_arrival = inputs.arrival
        for key, static in ((k.tf, False), (k.tf_static, True)):

            def on_tf(sample: zenoh.Sample, static: bool = static) -> None:
                payload = sample.payload.to_bytes()
                tf_arrival("tf_static" if static else "tf")(payload)  # numbered, recorded
                tf.offer_bytes(payload, static)

            if static:
                # tf_static is latched in ROS (transient local): robot_state_publisher sends it
                # once, and zenoh-bridge-ros2dds and rmw_zenoh keep it in an AdvancedPublisher
                # cache. A late subscriber only gets it by asking those caches for history.
                sub = zenoh_ext.declare_advanced_subscriber(
                    session, key, on_tf, history=LATE_JOINER_HISTORY
                )
            else:
                sub = session.declare_subscriber(key, on_tf)
            inputs.add_closer(_undeclarer(sub))


def _source(sample: zenoh.Sample) -> str:
    """The sample's publisher (``rmw_zenoh.sample_source``), for per-publisher time lines."""
    attachment = sample.attachment
    return sample_source(None if attachment is None else attachment.to_bytes(), sample.source_info)


def _undeclarer(sub: Any) -> Callable[[], None]:
    def undeclare() -> None:
        try:
            sub.undeclare()
        except zenoh.ZError:  # the session went first; nothing left to undeclare
            pass

    return undeclare


def zenoh_runtime(
    session: zenoh.Session,
    models: Mapping[str, ModelLike],
    spec: Spec,
    config: RuntimeConfig,
    *,
    clock: TimeSource | None = None,
    tap: Callable[[str, bytes | bytearray | memoryview], None] | None = None,
) -> Runtime:
    """A runtime bound to ``session`` under ``config.namespace`` (not started yet); ``tap``
    gets every input payload as it arrives (``Inputs.set_tap``; ``pew-nav run --record``)."""
    clock = clock or MonotonicClock()
    k = config.keys()
    inputs = Inputs.create(spec, config, clock)
    if tap is not None:
        inputs.set_tap(tap)
    if config.zenoh.key_layout == "rmw_zenoh":
        k_in, k_out, graph = _rmw_zenoh_layout(session, config, k)
        outputs = ZenohOutputs(session, k_out, graph)
        subscribe_inputs(inputs, session, k_in)
        return Runtime(models, inputs, outputs, spec, config, clock=clock)
    outputs = ZenohOutputs(session, k)
    subscribe_inputs(inputs, session, k)
    return Runtime(models, inputs, outputs, spec, config, clock=clock)


def _rmw_zenoh_layout(session: zenoh.Session, config: RuntimeConfig, k: Keys) -> tuple[Any, ...]:
    """Input keys (any type hash), output keys (ours) and the liveliness tokens."""
    nav, camera = config.navigation, config.sensors.camera
    cmd_vel = {"twist": Twist.ROS_TYPE, "twist-stamped": TwistStamped.ROS_TYPE}.get(nav.cmd_vel)
    roles = [r for r in ("scan", "image", "odom", "goal", "clock") if r != "image" or camera]
    inputs = {r: TOPICS[r][1].ROS_TYPE for r in roles}
    if camera and config.sensors.image_transport == "compressed":
        inputs["image"] = CompressedImage.ROS_TYPE
    if config.tf.enabled:
        inputs |= {r: TFMessage.ROS_TYPE for r in ("tf", "tf_static")}
    outputs = {r: TOPICS[r][1].ROS_TYPE for r in ("subgoal", "pew_values", "diagnostics")}
    if nav.cmd_wheels:
        outputs["cmd_wheels"] = WheelCommand.ROS_TYPE
    if cmd_vel is not None:
        outputs["cmd_vel"] = cmd_vel
    z = config.zenoh
    hashes = z.type_hash
    if hashes == "auto":
        hashes = discover_type_hashes(session, z.domain_id, z.type_hash_wait_s)
    # Publishers a config leaves unused keep a key nobody reads, and no token.
    all_out = {**outputs, "cmd_wheels": WheelCommand.ROS_TYPE, "cmd_vel": cmd_vel or Twist.ROS_TYPE}
    k_in = rmw_keys(k, z.domain_id, inputs, any_hash=True)  # either convention is heard
    k_out = rmw_keys(k, z.domain_id, all_out, any_hash=False, hashes=hashes)
    namespace = "/" + k.namespace if k.namespace else ""
    node = RmwNode(z.domain_id, str(session.zid()), z.node_name, namespace, hashes=hashes)
    graph = Graph(
        session,
        node,
        {r: ("/" + getattr(k, r), t) for r, t in inputs.items()},
        {r: ("/" + getattr(k, r), t) for r, t in outputs.items()},
    )
    return k_in, k_out, graph

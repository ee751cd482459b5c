"""``pew-nav run`` configuration: one dataclass, nested one level, read from TOML.

Every field has a default that works for the spec's robot on loopback, so a config file only
lists what differs. Values the models were trained with (rates of the LL loop, arrival radii,
the subgoal timeout) are not here: they come from the spec, which the models carry and the
runtime checks. ``docs/runtime.md`` is the reference for every field; a test keeps it complete.

Unknown sections or keys are errors, not warnings: a misspelt ``scan_timout_s`` silently
falling back to its default is exactly the kind of mistake a robot should refuse to start with.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from pew_runtime.cli.files import UserFileError, read_user_text
from pew_runtime.contract.dwa import DWAConfig
from pew_runtime.contract.navigation import DECISIONS
from pew_runtime.contract.spec import DEFAULT_SPEC, Spec, SpecError
from pew_runtime.node.sensor_adapt import Mount
from pew_runtime.wire.topics import Keys, keys, validate_namespace, validate_topic
from pew_runtime.wire.transport import BRIDGE_ENDPOINT, EPHEMERAL_ENDPOINT


class ConfigError(ValueError):
    """A config file or value the runtime will not start with; the message names the key."""


def _positive(section: str, obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{section}.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class ModelsConfig:
    """How the model set is opened (``--models DIR`` names the directory)."""

    threads: int = 1  # intra-op threads per InferenceSession: loops run side by side already
    dtype: str | None = None  # "fp32" or "int8" when the manifest lists both for a role
    spin: bool = False  # onnxruntime worker spinning: lower latency, but burns a core per model

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ConfigError(f"models.threads must be >= 1, got {self.threads}")
        if self.dtype not in (None, "fp32", "int8"):
            raise ConfigError(f"models.dtype must be 'fp32' or 'int8', got {self.dtype!r}")


@dataclass(frozen=True)
class LoopsConfig:
    """Loop rates and LL phase alignment. The LL rate is the spec's (the LL was trained at it)."""

    pew_rate_hz: float | None = None  # None: the spec's control.pew_rate_hz (5 Hz)
    hl_rate_hz: float | None = None  # None: the spec's control.hl_rate_hz (5 Hz)
    diagnostics_rate_hz: float = 1.0
    align_early_s: float = 0.025  # a scan this long before an LL deadline may start the tick
    align_slack_s: float = 0.02  # an LL tick waits this long past its deadline for a late scan
    stats_window: int = 1000  # samples behind each p50/p99 in diagnostics
    gil_switch_interval_s: float = 0.001  # sys.setswitchinterval: bounds GIL hand-over delay
    # A dry LL tick this long before each predicted scan (0: off), then busy-yield up to
    # ll_spin_s for it, so the real tick runs with warm caches (pew_runtime.node.loops: pre-warm).
    ll_prewarm_s: float = 0.002
    ll_spin_s: float = 0.004
    ll_rewarm_s: float = 0.0005  # repeat the dry tick this often while spinning (0: once)
    # PEW, HL, watchdog and diagnostics ticks drift (5 ms a tick at most) to midway between
    # scans, so their work never meets a scan's callback (pew_runtime.node.loops.MidpointPhase).
    between_scans: bool = True
    # Pin the runtime's threads (zenoh's too) to these CPUs; [] leaves placement to the OS.
    # One CPU keeps the pre-warmed caches and the scan's callback thread on the same core.
    cpus: tuple[int, ...] = ()
    # The PEW thread alone on these CPUs ([]: as loops.cpus): its milliseconds of convolutions
    # then neither take the LL's core nor evict its caches.
    pew_cpus: tuple[int, ...] = ()
    # Write the stage timestamps of every scan-claimed LL tick here at exit (pew_runtime.
    # tick_trace; `pew-nav bench --trace`); None: no trace.
    ll_trace_file: str | None = None

    def __post_init__(self) -> None:
        _positive("loops", self, "pew_rate_hz", "hl_rate_hz", "diagnostics_rate_hz")
        _positive("loops", self, "gil_switch_interval_s")
        if not 0 <= self.align_early_s < 0.5 or not 0 <= self.align_slack_s < 0.5:
            raise ConfigError("loops.align_early_s and loops.align_slack_s must be in [0, 0.5) s")
        if not 0 <= self.ll_prewarm_s <= self.align_early_s:
            raise ConfigError("loops.ll_prewarm_s must be in [0, loops.align_early_s]")
        if not 0 <= self.ll_spin_s < 0.05:
            raise ConfigError("loops.ll_spin_s must be in [0, 0.05) s")
        if not 0 <= self.ll_rewarm_s < 0.05:
            raise ConfigError("loops.ll_rewarm_s must be in [0, 0.05) s")
        for name in ("cpus", "pew_cpus"):
            cpus = getattr(self, name)
            if any(not isinstance(c, int) or isinstance(c, bool) or c < 0 for c in cpus):
                raise ConfigError(f"loops.{name} must be CPU numbers >= 0, got {list(cpus)}")
        if self.stats_window < 2:
            raise ConfigError(f"loops.stats_window must be >= 2, got {self.stats_window}")


@dataclass(frozen=True)
class WatchdogConfig:
    """When the LL commands zero wheel speeds whatever the policies say."""

    scan_timeout_s: float = 0.5  # newest valid scan older than this: stop
    odom_timeout_s: float = 0.5  # newest valid odometry older than this: stop
    image_timeout_s: float = 1.0  # PEW skips its tick when the newest valid image is older
    stall_timeout_s: float = 0.25  # no LL command for this long (LL thread stuck): send zero
    # Timeouts are held to a few control periods (config_limits); true allows up to 60 s.
    long_timeouts: bool = False

    def __post_init__(self) -> None:
        timeouts = (f.name for f in dataclasses.fields(self) if f.name.endswith("_timeout_s"))
        _positive("watchdog", self, *timeouts)


CMD_VEL_MODES = ("off", "twist", "twist-stamped")


@dataclass(frozen=True)
class InputsConfig:
    """How far a sensor stamp may stray from its topic's time line (pew_runtime.node.inputs)."""

    # Real time: a scan, image or odometry stamp whose offset from the runtime's clock moved
    # more than this from its topic's time line is refused (off_time_line). Not in lockstep.
    stamp_window_s: float = 2.0

    def __post_init__(self) -> None:
        _positive("inputs", self, "stamp_window_s")


@dataclass(frozen=True)
class NavigationConfig:
    """HL decisions and the commands the runtime publishes."""

    pew_max_age_s: float = 1.0  # the HL decides only with PEW values at most this old
    contact_distance_m: float | None = None  # a return nearer than this is contact: stop and
    # fail the goal (as a collision ends a training episode). None: the robot's body radius;
    # 0 turns the check off.
    odom_frame: str = "odom"  # goals must be in this frame (or have an empty frame_id)
    # Body velocity on cmd_vel: "off", "twist" (geometry_msgs/Twist) or "twist-stamped"
    # (geometry_msgs/TwistStamped, what Jazzy's diff_drive_controller takes); beside
    # cmd_wheels, or instead of it with cmd_wheels = false. Every stop zeroes both.
    cmd_vel: str = "off"
    cmd_vel_frame: str = "base_link"  # TwistStamped header.frame_id
    cmd_wheels: bool = True  # publish sensor_msgs/JointState wheel speeds on cmd_wheels
    # "learned": the PEW/HL/LL models of --models. "dwa": the classical Dynamic Window Approach of
    # pew_runtime.contract.dwa (parameters in [dwa]) drives straight at the goal; no model is
    # loaded.
    controller: str = "learned"
    # Pass the LL's wheel commands through DWA's admissibility check (parameters in [dwa]): a
    # command whose arc would come within dwa.margin of a lidar point, or could not brake
    # before it, is swapped for the nearest admissible one (pew_runtime.contract.dwa.ShieldedModel).
    # Not in the paper, but on by default: through this runtime on pybullet physics it takes
    # PEW-HRL on scanned homes from 0.556 success and 0.400 collisions to 0.867 and none
    # (docs/results.md, "The safety layer: DWA's check under the learned LL"). false runs the
    # paper's LL alone.
    shield: bool = True
    # No rotation subgoal right after one the other way
    # (pew_runtime.contract.navigation.turn_back_mask): not in the paper (docs/results.md, "Why PEW
    # adds little: the HL experiments on val", point 2). Unset: as the HL model was trained (its
    # metadata's training_config.no_turn_back); true/false: always on/off.
    no_turn_back: bool | None = None
    # When the HL decides. "subgoal-end": in the LL tick that finds the subgoal over (reached,
    # turned, timed out), PEW on the newest image and scan, then the HL, then the LL on the new
    # subgoal, all in that tick, as the training env decides; the PEW and HL loops do not run.
    # "schedule": PEW and HL on their own fixed-rate loops (loops.pew_rate_hz / hl_rate_hz);
    # a decision then comes up to one HL period late, on PEW values up to one PEW period old.
    # Through the deployed stack that costs 4.4 points of success and 1.27x the collisions on
    # 160 val episodes (docs/results.md, "Decision timing").
    # Lockstep (sim.enabled) follows the same setting on sim time.
    decisions: str = "subgoal-end"

    def __post_init__(self) -> None:
        _positive("navigation", self, "pew_max_age_s")
        if self.decisions not in DECISIONS:
            raise ConfigError(
                f"navigation.decisions must be one of {', '.join(DECISIONS)}, "
                f"got {self.decisions!r}"
            )
        if self.controller not in CONTROLLERS:
            raise ConfigError(
                f"navigation.controller must be one of {', '.join(CONTROLLERS)}, "
                f"got {self.controller!r}"
            )
        if self.cmd_vel not in CMD_VEL_MODES:
            raise ConfigError(
                f"navigation.cmd_vel must be one of {', '.join(CMD_VEL_MODES)}, "
                f"got {self.cmd_vel!r}"
            )
        if self.cmd_vel == "off" and not self.cmd_wheels:
            raise ConfigError(
                "navigation.cmd_wheels = false with navigation.cmd_vel = 'off': "
                "nothing would drive the robot"
            )
        if self.contact_distance_m is not None and not (
            math.isfinite(self.contact_distance_m) and self.contact_distance_m >= 0
        ):
            raise ConfigError(
                f"navigation.contact_distance_m must be >= 0, got {self.contact_distance_m!r}"
            )


CONTROLLERS = ("learned", "dwa")


@dataclass(frozen=True)
class SimConfig:
    """Lockstep simulation time (``--sim-time``)."""

    enabled: bool = False  # time from the clock topic; one LL tick per scan; deterministic
    sync_timeout_s: float = 0.5  # wall seconds a step waits for the odometry of its scan

    def __post_init__(self) -> None:
        _positive("sim", self, "sync_timeout_s")


MOUNT_SOURCES = ("tf", "config")
IMAGE_TRANSPORTS = ("raw", "compressed")


@dataclass(frozen=True)
class SensorsConfig:
    """How the robot's own lidar and camera are brought to the spec's
    (pew_runtime.node.sensor_adapt)."""

    # Resample other lidar layouts and convert/resize other images; false: refuse them.
    adapt: bool = True
    # Whether the robot has a camera. false (a TurtleBot3 Burger): the runtime drives the
    # lidar-only HL (hl-lidar, no PEW) and subscribes no image; a model set without one is
    # refused at start.
    camera: bool = True
    # "raw": sensor_msgs/Image on topics.image. "compressed": sensor_msgs/CompressedImage (JPEG
    # or PNG, image_transport's ".../compressed"), decoded with Pillow on the camera's thread.
    image_transport: str = "raw"
    # Images (raw, or as a compressed one's header declares) above this many pixels are refused
    # before they are converted or decoded; compressed payloads above 4 bytes a pixel as well.
    image_max_pixels: int = 4096 * 4096
    # Where the lidar's mount on base_link comes from. "tf": tf_static base_link -> the scan's
    # frame (a scan in base_link itself needs none), unless lidar_x/y/yaw below set one; a scan
    # in a frame whose mount is not known yet is refused, never read as if centred. "config":
    # lidar_x/y/yaw alone, even all zero (a robot that publishes no TF).
    mount: str = "tf"
    # The lidar's mount on base_link (m, m, rad); applied when resampling its scans.
    lidar_x: float = 0.0
    lidar_y: float = 0.0
    lidar_yaw: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lidar_x", "lidar_y", "lidar_yaw"):
            value = getattr(self, name)
            if not math.isfinite(value) or abs(value) > 10.0:
                raise ConfigError(f"sensors.{name} must be finite and within 10, got {value!r}")
        if not self.adapt and self.lidar_mount() != Mount():
            raise ConfigError("sensors.lidar_x/y/yaw need sensors.adapt = true")
        if self.image_transport not in IMAGE_TRANSPORTS:
            raise ConfigError(
                f"sensors.image_transport must be one of {', '.join(IMAGE_TRANSPORTS)}, "
                f"got {self.image_transport!r}"
            )
        if self.mount not in MOUNT_SOURCES:
            raise ConfigError(
                f"sensors.mount must be one of {', '.join(MOUNT_SOURCES)}, got {self.mount!r}"
            )

    def lidar_mount(self) -> Mount:
        return Mount(self.lidar_x, self.lidar_y, self.lidar_yaw)


@dataclass(frozen=True)
class TfConfig:
    """TF (pew_runtime.node.tf_buffer): goals in other frames, the lidar's mount from tf_static."""

    enabled: bool = True  # subscribe tf and tf_static; false: goals must be in the odom frame
    buffer_s: float = 10.0  # how much of each moving transform is kept
    base_frame: str = "base_link"  # the robot's frame the lidar's static mount is read in

    def __post_init__(self) -> None:
        _positive("tf", self, "buffer_s")
        if not self.base_frame:
            raise ConfigError("tf.base_frame must not be empty")


@dataclass(frozen=True)
class TopicsConfig:
    """Topic remaps, as ROS remapping rules (``scan = "base_scan"``): a relative name stays
    under the namespace, an absolute one ("/scan") does not. None: the standard topic."""

    scan: str | None = None  # sensor_msgs/LaserScan in ("scan")
    image: str | None = None  # sensor_msgs/Image in ("camera/image_raw")
    odom: str | None = None  # nav_msgs/Odometry in ("odom")
    goal: str | None = None  # geometry_msgs/PoseStamped in ("goal_pose")
    clock: str | None = None  # rosgraph_msgs/Clock in, lockstep ("clock")
    cmd_wheels: str | None = None  # JointState out ("cmd_wheels")
    cmd_vel: str | None = None  # Twist / TwistStamped out ("cmd_vel")
    subgoal: str | None = None  # PointStamped out ("pew/subgoal")
    pew_values: str | None = None  # Float32MultiArray out ("pew/values")
    diagnostics: str | None = None  # DiagnosticArray out ("diagnostics")
    tf: str | None = None  # tf2_msgs/TFMessage in ("tf"; "/tf" when not namespaced)
    tf_static: str | None = None  # tf2_msgs/TFMessage in ("tf_static")

    def __post_init__(self) -> None:
        for name, topic in self.remaps().items():
            try:
                validate_topic(topic)
            except ValueError as exc:
                raise ConfigError(f"topics.{name}: {exc}") from exc

    def remaps(self) -> dict[str, str]:
        """The remapped topics only (attribute of ``messages.Keys`` -> topic)."""
        return {f.name: v for f in dataclasses.fields(self) if (v := getattr(self, f.name))}


KEY_LAYOUTS = ("bridge", "rmw_zenoh")
TYPE_HASH_MODES = ("rihs01", "none", "auto")


@dataclass(frozen=True)
class ZenohConfig:
    """The zenoh session. Defaults obey the network rule: loopback only, no multicast."""

    mode: str = "peer"
    connect: tuple[str, ...] = (BRIDGE_ENDPOINT,)  # the bridge / robot router
    listen: tuple[str, ...] = (EPHEMERAL_ENDPOINT,)
    config_file: str | None = None  # a zenoh JSON5 file; its values win over these
    # This process's zenoh login, one line "user:password" (transport/auth/usrpwd; with
    # configs/zenoh-secure.json5). None: the config file's, if any.
    credentials_file: str | None = None
    # "bridge": keys as zenoh-bridge-ros2dds carries topics (robot0/scan). "rmw_zenoh": as
    # rmw_zenoh does (<domain>/<topic>/<type>/<hash>, liveliness tokens, attachments).
    key_layout: str = "bridge"
    domain_id: int = 0  # ROS_DOMAIN_ID, for the rmw_zenoh layout
    node_name: str = "pew_runtime"  # the node the rmw_zenoh layout shows in the ROS graph
    # What the rmw_zenoh layout's keys and tokens carry for a type hash: "rihs01" (Iron and
    # later, Jazzy), "none" (Humble's TypeHashNotSupported), or "auto": read it off the
    # robot's own liveliness tokens at start (refused when it speaks both, or nobody answers
    # within type_hash_wait_s).
    type_hash: str = "rihs01"
    type_hash_wait_s: float = 3.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "connect", tuple(self.connect))
        object.__setattr__(self, "listen", tuple(self.listen))
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh.mode must be peer, client or router, got {self.mode!r}")
        if self.key_layout not in KEY_LAYOUTS:
            raise ConfigError(
                f"zenoh.key_layout must be one of {', '.join(KEY_LAYOUTS)}, got {self.key_layout!r}"
            )
        if self.type_hash not in TYPE_HASH_MODES:
            raise ConfigError(
                f"zenoh.type_hash must be one of {', '.join(TYPE_HASH_MODES)}, "
                f"got {self.type_hash!r}"
            )
        if not 0 <= self.domain_id <= 232:  # ROS 2's range for ROS_DOMAIN_ID
            raise ConfigError(f"zenoh.domain_id must be in 0..232, got {self.domain_id}")
        try:
            validate_namespace(self.node_name)
        except ValueError as exc:
            raise ConfigError(f"zenoh.node_name: {exc}") from exc
        if not self.node_name or "/" in self.node_name:
            raise ConfigError(f"zenoh.node_name must be one ROS name token, got {self.node_name!r}")


@dataclass(frozen=True)
class RuntimeConfig:
    namespace: str = "robot0"  # key prefix, as zenoh-bridge-ros2dds namespaces topics
    spec_file: str | None = None  # the robot's spec as JSON; None: the default spec
    models: ModelsConfig = field(default_factory=ModelsConfig)
    loops: LoopsConfig = field(default_factory=LoopsConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    inputs: InputsConfig = field(default_factory=InputsConfig)
    navigation: NavigationConfig = field(default_factory=NavigationConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    tf: TfConfig = field(default_factory=TfConfig)
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    dwa: DWAConfig = field(default_factory=DWAConfig)  # with navigation.controller = "dwa"

    def __post_init__(self) -> None:
        try:
            validate_namespace(self.namespace)
        except ValueError as exc:
            raise ConfigError(f"namespace: {exc}") from exc
        if self.navigation.decisions == "subgoal-end":
            # Settings of loops that this mode does not run: refused rather than ignored.
            unused = [
                f"loops.{name}"
                for name in ("pew_rate_hz", "hl_rate_hz", "pew_cpus")
                if getattr(self.loops, name)
            ]
            if unused:
                raise ConfigError(
                    f"{', '.join(unused)} set, but with navigation.decisions = 'subgoal-end' "
                    "(the default) PEW and HL run inside the LL tick, with no loops of their "
                    "own; set navigation.decisions = 'schedule' to run them on their own loops"
                )

    def keys(self) -> Keys:
        """Every key expression: the namespace with the ``[topics]`` remaps applied."""
        return keys(self.namespace, self.topics.remaps())

    # ------------------------------------------------------------------------ (de)serialise
    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RuntimeConfig:
        return _build(cls, data, "")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        """The resolved config as TOML (None values, which TOML cannot hold, are left out)."""
        top, sections = [], []
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                lines = [f"{k} = {toml_value(v)}" for k, v in value.items() if v is not None]
                sections.append(f"[{key}]\n" + "\n".join(lines))
            elif value is not None:
                top.append(f"{key} = {toml_value(value)}")
        return "\n".join(top) + "\n\n" + "\n\n".join(sections) + "\n"

    def spec(self) -> Spec:
        """The spec the models must match: ``spec_file`` or the default."""
        if self.spec_file is None:
            return DEFAULT_SPEC
        path = Path(self.spec_file)
        try:
            return Spec.from_json(read_user_text(path))
        except UserFileError as exc:
            raise ConfigError(f"spec_file {path} {exc}") from None
        except OSError as exc:
            raise ConfigError(f"spec_file {path}: {exc.strerror or exc}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"spec_file {path} is not UTF-8 text (byte {exc.start})") from exc
        except SpecError as exc:
            raise ConfigError(f"spec_file {path}: {exc}") from exc


def toml_value(value: Any) -> str:
    """One config value as TOML (bool, number, string, list)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    return repr(value)


def _check_type(where: str, value: Any, hint: Any) -> Any:
    """Coerce TOML values to the field's type (int -> float, list -> tuple) or refuse."""
    text = str(hint)
    optional = "None" in text
    if value is None and optional:
        return None
    if text.startswith("tuple"):
        element = int if "int" in text else str
        listed = isinstance(value, list | tuple)  # a scalar (cpus = 5) is not a list of one
        if listed and all(isinstance(v, element) and not isinstance(v, bool) for v in value):
            return tuple(value)
    elif "bool" in text:
        if isinstance(value, bool):
            return value
    elif "float" in text:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif "int" in text:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif "str" in text and isinstance(value, str):
        return value
    name = hint.__name__ if isinstance(hint, type) else text.replace("typing.", "")
    raise ConfigError(f"{where} must be {name}, got {value!r}")


# Keys that moved, so an old config gets told where rather than only "unknown".
MOVED_KEYS = {"sim.": {"decisions": "navigation.decisions"}}


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a table, got {data!r}")
    hints = get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for old, new in MOVED_KEYS.get(prefix, {}).items():
        if old in data:
            raise ConfigError(f"{prefix}{old} is now {new} (it applies in real time too)")
    unknown = sorted(set(data) - known)
    if unknown:
        names = ", ".join(prefix + k for k in unknown)
        raise ConfigError(f"unknown config key(s): {names} (known: {', '.join(sorted(known))})")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _build(hint, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_type(prefix + name, value, hint)
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from exc
    except ValueError as exc:  # a section's own check (e.g. DWAConfig) names the field
        raise ConfigError(str(exc)) from exc


def load_config(path: str | Path | None, base: dict[str, Any] | None = None) -> RuntimeConfig:
    """Read a TOML file (None: all defaults). Raises :class:`ConfigError` with the reason.

    ``base`` (a robot profile's tables, ``pew_runtime.node.robot_profiles``) lies under the
    file: the file's keys win, key by key within each table."""
    if path is None:
        return RuntimeConfig() if base is None else RuntimeConfig.from_dict(base)
    path = Path(path)
    try:
        data = tomllib.loads(read_user_text(path))
    except UserFileError as exc:
        raise ConfigError(f"config {path} {exc}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config {path} is not UTF-8 text (byte {exc.start})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {path} is not valid TOML: {exc}") from exc
    if base is not None:
        data = _layered(base, data)
    try:
        return RuntimeConfig.from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"config {path}: {exc}") from exc


def _layered(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: tables merge key by key, any other value of ``over`` wins."""
    out = dict(base)
    for key, value in over.items():
        below = out.get(key)
        out[key] = (
            _layered(below, value) if isinstance(value, dict) and isinstance(below, dict) else value
        )
    return out

"""The sim bridge's episode protocol: key names and the JSON payloads of its queryables.

Sensor and command traffic is ROS 2 CDR (docs/design.md section 6, :mod:`pew_runtime.wire`).
Episodes are not a ROS concept, so their control plane is plain JSON on zenoh queryables
(see ``docs/bridge.md``):

* ``{ns}/sim/reset``   (queryable) body :class:`ResetRequest` -> :class:`ResetReply`
* ``{ns}/sim/status``  (queryable) empty body                -> :class:`EpisodeStatus`
* ``{ns}/sim/episode`` (publication) :class:`EpisodeStatus` on every episode start and end

A malformed request gets a zenoh *error* reply whose payload is ``{"error": "<message>"}``.

This module is pure Python (no numpy, no pybullet; zenoh only inside the client helpers), so an
evaluation harness or the onboard runtime can import it without the sim extra.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from enum import StrEnum
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

RESET_TOPIC = "sim/reset"  # the same as pew_runtime.wire.keys(ns).reset
STATUS_TOPIC = "sim/status"
EPISODE_TOPIC = "sim/episode"

# Used when a reset names neither start/goal nor band: sample_start_goal's default, the
# paper's longest distance bin.
DEFAULT_BAND: tuple[float, float] = (8.0, 10.0)
DEFAULT_TIME_LIMIT_S = 120.0


class ProtocolError(ValueError):
    """A payload that is not a valid message of this protocol; the text says what is wrong."""


class EpisodeQueryError(RuntimeError):
    """The bridge answered a query with an error, or did not answer at all."""


class EpisodeState(StrEnum):
    """Where an episode stands. Every state but ``idle`` and ``running`` is an ending."""

    IDLE = "idle"  # no episode started yet: commands drive the robot, nothing can end
    RUNNING = "running"
    ARRIVED = "arrived"
    COLLISION = "collision"
    TIMEOUT = "timeout"

    @property
    def terminal(self) -> bool:
        return self not in (EpisodeState.IDLE, EpisodeState.RUNNING)


class BridgeMode(StrEnum):
    REALTIME = "realtime"
    LOCKSTEP = "lockstep"


@dataclass(frozen=True)
class SimKeys:
    """Key expressions of the episode protocol under one namespace."""

    reset: str
    status: str
    episode: str


def sim_keys(ns: str = "robot0") -> SimKeys:
    """Keys under ``ns`` ("" for none). Namespace validation is ``pew_runtime.wire``'s job;
    this module stays dependency-free, so it only refuses the obvious mistakes."""
    if not isinstance(ns, str) or ns.startswith("/") or ns.endswith("/"):
        raise ValueError(f"namespace must be a string without leading/trailing '/', got {ns!r}")
    prefix = f"{ns}/" if ns else ""
    return SimKeys(
        reset=prefix + RESET_TOPIC, status=prefix + STATUS_TOPIC, episode=prefix + EPISODE_TOPIC
    )


# ----------------------------------------------------------------------------------------------
# Field validation
# ----------------------------------------------------------------------------------------------


def _number(value: Any, name: str) -> float:
    # bool is an int in Python; true/false as a coordinate is always a client bug.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(f"{name} must be a number, got {json.dumps(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise ProtocolError(f"{name} must be finite, got {value}")
    return out


def _vector(value: Any, name: str, sizes: Sequence[int]) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) not in sizes:
        expected = " or ".join(f"{n} numbers" for n in sizes)
        raise ProtocolError(f"{name} must be a list of {expected}, got {json.dumps(value)}")
    return tuple(_number(v, f"{name}[{i}]") for i, v in enumerate(value))


def _integer(value: Any, name: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ProtocolError(f"{name} must be an integer >= {minimum}, got {json.dumps(value)}")
    return value


def _world(value: Any) -> str | int:
    if isinstance(value, str) and value.strip():
        return value.strip()
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    raise ProtocolError(
        f"world must be a world name (e.g. 'test-a'), a seed >= 0 or a map path, got "
        f"{json.dumps(value)}"
    )


def _parse_object(payload: bytes | str | Mapping[str, Any], what: str) -> dict[str, Any]:
    if isinstance(payload, Mapping):
        return dict(payload)
    text = payload.decode("utf-8", errors="replace") if isinstance(payload, bytes) else payload
    if not text.strip():
        return {}
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"{what} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"{what} must be a JSON object, got {type(data).__name__}")
    return data


def _check_known(data: Mapping[str, Any], cls: type, what: str) -> None:
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ProtocolError(f"{what}: unknown field(s) {unknown}; known: {known}")


def dumps(data: Mapping[str, Any]) -> bytes:
    """Strict JSON (NaN and inf are not JSON; unreachable distances are null instead)."""
    return json.dumps(data, allow_nan=False, separators=(",", ":")).encode()


# ----------------------------------------------------------------------------------------------
# Payloads
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ResetRequest:
    """Start a new episode. Every field is optional:

    * ``world``: name, seed or a map file in the bridge's ``--maps`` directories; the bridge
      reloads when it differs from the loaded one.
    * ``start`` [x, y] or [x, y, yaw] and ``goal`` [x, y] (world/odom frame, m, rad): a given
      task. ``goal`` alone starts from where the robot stands (no teleport).
    * ``band`` [lo, hi] (m) and ``seed``: sample start and goal with ``sample_start_goal``
      (default band :data:`DEFAULT_BAND`, default seed the new episode's id). Used when neither
      start nor goal is given.
    * ``time_limit_s``: sim seconds before the episode ends as ``timeout`` (bridge default
      otherwise).
    """

    world: str | int | None = None
    start: tuple[float, float, float] | None = None
    goal: tuple[float, float] | None = None
    band: tuple[float, float] | None = None
    seed: int | None = None
    time_limit_s: float | None = None

    def __post_init__(self) -> None:
        if self.start is not None and len(self.start) != 3:
            raise ProtocolError(f"start must be (x, y, yaw), got {self.start}")
        if self.goal is not None and len(self.goal) != 2:
            raise ProtocolError(f"goal must be (x, y), got {self.goal}")
        if self.start is not None and self.goal is None:
            raise ProtocolError("start needs a goal (give both, goal alone, or neither)")
        given = self.goal is not None
        if given and (self.band is not None or self.seed is not None):
            raise ProtocolError("band/seed sample a task; they cannot be combined with a goal")
        if self.band is not None:
            lo, hi = self.band
            if not 0.0 <= lo <= hi:
                raise ProtocolError(f"band must satisfy 0 <= lo <= hi, got {list(self.band)}")
        if self.time_limit_s is not None and self.time_limit_s <= 0:
            raise ProtocolError(f"time_limit_s must be > 0, got {self.time_limit_s}")

    @classmethod
    def from_json(cls, payload: bytes | str | Mapping[str, Any]) -> ResetRequest:
        """Parse and validate; raises :class:`ProtocolError` with a message fit for the client."""
        data = _parse_object(payload, "reset request")
        _check_known(data, cls, "reset request")
        start = data.get("start")
        if start is not None:
            start = _vector(start, "start", (2, 3))
            start = (*start, 0.0) if len(start) == 2 else start
        goal = data.get("goal")
        band = data.get("band")
        seed = data.get("seed")
        limit = data.get("time_limit_s")
        return cls(
            world=None if data.get("world") is None else _world(data["world"]),
            start=start,  # type: ignore[arg-type]  # length checked above
            goal=None if goal is None else _vector(goal, "goal", (2,)),  # type: ignore[arg-type]
            band=None if band is None else _vector(band, "band", (2,)),  # type: ignore[arg-type]
            seed=None if seed is None else _integer(seed, "seed"),
            time_limit_s=None if limit is None else _number(limit, "time_limit_s"),
        )

    def to_json(self) -> bytes:
        return dumps({k: v for k, v in asdict(self).items() if v is not None})


@dataclass(frozen=True)
class ResetReply:
    """What episode the bridge started. ``stamp`` is the sim time the episode's clock starts at
    (the stamp of its ``goal_pose``; in lockstep one period later, see ``Episodes.begin``);
    ``geodesic_m`` is null when the goal is unreachable."""

    episode: int
    world: str
    start: tuple[float, float, float]
    goal: tuple[float, float]
    euclidean_m: float
    geodesic_m: float | None
    time_limit_s: float
    stamp: float

    def to_json(self) -> bytes:
        return dumps(asdict(self))

    @classmethod
    def from_json(cls, payload: bytes | str | Mapping[str, Any]) -> ResetReply:
        data = _parse_object(payload, "reset reply")
        _check_known(data, cls, "reset reply")
        try:
            return cls(
                episode=_integer(data["episode"], "episode", 1),
                world=str(data["world"]),
                start=_vector(data["start"], "start", (3,)),  # type: ignore[arg-type]
                goal=_vector(data["goal"], "goal", (2,)),  # type: ignore[arg-type]
                euclidean_m=_number(data["euclidean_m"], "euclidean_m"),
                geodesic_m=_optional_number(data["geodesic_m"], "geodesic_m"),
                time_limit_s=_number(data["time_limit_s"], "time_limit_s"),
                stamp=_number(data["stamp"], "stamp"),
            )
        except KeyError as exc:
            raise ProtocolError(f"reset reply lacks field {exc.args[0]!r}") from None


def _optional_number(value: Any, name: str) -> float | None:
    return None if value is None else _number(value, name)


@dataclass(frozen=True)
class EpisodeStatus:
    """The bridge's answer on ``sim/status`` (and what it publishes on ``sim/episode``).

    ``episode`` is 0 before the first reset. Times are sim seconds: ``sim_time_s`` is the
    bridge clock (what ``/clock`` says), ``time_s`` the time since the episode began.
    ``pose`` is ground truth [x, y, yaw]; ``collisions`` counts contacts begun this episode.
    """

    episode: int
    state: EpisodeState
    world: str
    mode: BridgeMode
    sim_time_s: float
    time_s: float
    time_limit_s: float
    path_length_m: float
    pose: tuple[float, float, float]
    goal: tuple[float, float] | None
    distance_to_goal_m: float | None
    collisions: int

    def to_json(self) -> bytes:
        data = asdict(self)
        data["state"], data["mode"] = self.state.value, self.mode.value
        return dumps(data)

    @classmethod
    def from_json(cls, payload: bytes | str | Mapping[str, Any]) -> EpisodeStatus:
        data = _parse_object(payload, "episode status")
        _check_known(data, cls, "episode status")
        try:
            goal = data["goal"]
            return cls(
                episode=_integer(data["episode"], "episode"),
                state=EpisodeState(data["state"]),
                world=str(data["world"]),
                mode=BridgeMode(data["mode"]),
                sim_time_s=_number(data["sim_time_s"], "sim_time_s"),
                time_s=_number(data["time_s"], "time_s"),
                time_limit_s=_number(data["time_limit_s"], "time_limit_s"),
                path_length_m=_number(data["path_length_m"], "path_length_m"),
                pose=_vector(data["pose"], "pose", (3,)),  # type: ignore[arg-type]
                goal=None if goal is None else _vector(goal, "goal", (2,)),  # type: ignore[arg-type]
                distance_to_goal_m=_optional_number(
                    data["distance_to_goal_m"], "distance_to_goal_m"
                ),
                collisions=_integer(data["collisions"], "collisions"),
            )
        except KeyError as exc:
            raise ProtocolError(f"episode status lacks field {exc.args[0]!r}") from None
        except ValueError as exc:  # an unknown state or mode string
            raise ProtocolError(f"episode status: {exc}") from None


def error_payload(message: str) -> bytes:
    """Body of an error reply."""
    return dumps({"error": message})


def error_message(payload: bytes) -> str:
    """The message of an error reply (the raw text when it is not ours)."""
    text = payload.decode("utf-8", errors="replace")
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return text
    return str(data.get("error", text)) if isinstance(data, dict) else text


# ----------------------------------------------------------------------------------------------
# Client helpers (an eval harness, tests, an operator script)
# ----------------------------------------------------------------------------------------------


def query(session: zenoh.Session, key: str, payload: bytes = b"", timeout_s: float = 10.0) -> bytes:
    """One query, one answer. Raises :class:`EpisodeQueryError` on an error reply or none."""
    import zenoh  # lazily: this module must import without a zenoh session in sight

    replies = session.get(
        key, payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=timeout_s
    )
    for reply in replies:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        raise EpisodeQueryError(f"{key}: {error_message(reply.err.payload.to_bytes())}")
    raise EpisodeQueryError(f"{key}: no reply within {timeout_s:g} s (is the bridge running?)")


def reset_episode(
    session: zenoh.Session,
    request: ResetRequest | None = None,
    ns: str = "robot0",
    timeout_s: float = 30.0,
) -> ResetReply:
    """Start an episode (a world reload can take a few seconds, hence the longer timeout)."""
    body = (request or ResetRequest()).to_json()
    return ResetReply.from_json(query(session, sim_keys(ns).reset, body, timeout_s))


def episode_status(
    session: zenoh.Session, ns: str = "robot0", timeout_s: float = 5.0
) -> EpisodeStatus:
    return EpisodeStatus.from_json(query(session, sim_keys(ns).status, b"", timeout_s))


def parse_status_request(payload: bytes | str) -> None:
    """A status query takes no parameters: an empty body or ``{}``. Anything else is refused,
    so a client that believes it is asking something specific learns that it is not."""
    data = _parse_object(payload, "status request")
    if data:
        raise ProtocolError(f"status request takes no fields, got {sorted(data)}")

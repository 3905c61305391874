"""Zenoh key expressions: builders, subscriber patterns and parsers.

Every name that goes into a key (robot, behaviour, DOF, role, admin command) is one chunk
matching ``[a-z0-9_-]+`` (at most 64 characters). That keeps keys free of Zenoh wildcards
(``*``, ``**``, ``$*``), of verbatim chunks (``@``), of selectors (``?``, ``#``) and of
accidental extra levels (``/``), so a key built here is always concrete and a pattern is only
ever wild where the caller asked for it.
"""

import re
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal, get_args

NAME_PATTERN = r"[a-z0-9_-]+"
MAX_NAME_LEN = 64
_NAME_RE = re.compile(rf"{NAME_PATTERN}\Z")

ANY = "*"
"""The single-chunk Zenoh wildcard used by the ``*_pattern`` builders."""

AdminCommand = Literal["status", "checkpoint", "pause", "resume", "epsilon"]
ADMIN_COMMANDS: tuple[AdminCommand, ...] = get_args(AdminCommand)

Role = Literal["daemon", "learner", "plant", "dashboard"]
ROLES: tuple[Role, ...] = get_args(Role)


class PlantTopic(StrEnum):
    """Suffixes under ``uris/{robot}/``."""

    SENSORS = "sensors"
    VELOCITY_COMMAND = "cmd/velocity"
    GROUND_TRUTH = "truth"


class StreamTopic(StrEnum):
    """Suffixes under ``sonql/{robot}/{behavior}/{dof}/``."""

    SAMPLES = "samples"
    WEIGHTS = "weights"
    TELEMETRY = "telemetry"
    LEARNER_STATS = "learner/stats"
    SPEC = "spec"


class BehaviourTopic(StrEnum):
    """Suffixes under ``sonql/{robot}/{behavior}/``: the external behaviour's plant."""

    OBSERVATION = "observation"
    ACTION = "action"


class InvalidKeyError(ValueError):
    """A name or key does not follow the key rule; raised by builders and parsers alike."""


def validate_name(value: str, what: str = "name") -> str:
    """Return ``value`` if it is a legal key chunk, else raise InvalidKeyError naming ``what``."""
    if not isinstance(value, str) or len(value) > MAX_NAME_LEN or not _NAME_RE.match(value):
        raise InvalidKeyError(f"{what} {value!r} must be 1-{MAX_NAME_LEN} characters of [a-z0-9_-]")
    return value


@dataclass(frozen=True, slots=True)
class StreamId:
    """One learning stream: a behaviour learning one DOF of one robot. Unpacks as a 3-tuple."""

    robot: str
    behavior: str
    dof: str

    def __post_init__(self) -> None:
        validate_name(self.robot, "robot")
        validate_name(self.behavior, "behavior")
        validate_name(self.dof, "dof")

    def __iter__(self) -> Iterator[str]:
        return iter((self.robot, self.behavior, self.dof))


def _chunk_or_any(value: str | None, what: str) -> str:
    return ANY if value is None else validate_name(value, what)


def plant_key(robot: str, topic: PlantTopic) -> str:
    """``uris/{robot}/{topic}``: the plant's sensors, its velocity command, its ground truth."""
    return f"uris/{validate_name(robot, 'robot')}/{PlantTopic(topic)}"


def plant_pattern(topic: PlantTopic, robot: str | None = None) -> str:
    """Like plant_key, with ``*`` for an omitted robot (e.g. ``uris/*/truth``)."""
    return f"uris/{_chunk_or_any(robot, 'robot')}/{PlantTopic(topic)}"


def stream_key(stream: StreamId, topic: StreamTopic) -> str:
    """``sonql/{robot}/{behavior}/{dof}/{topic}``."""
    return f"sonql/{stream.robot}/{stream.behavior}/{stream.dof}/{StreamTopic(topic)}"


def stream_pattern(
    topic: StreamTopic,
    robot: str | None = None,
    behavior: str | None = None,
    dof: str | None = None,
) -> str:
    """Like stream_key, ``*`` per omitted name: ``(SAMPLES)`` → ``sonql/*/*/*/samples``."""
    return (
        f"sonql/{_chunk_or_any(robot, 'robot')}/{_chunk_or_any(behavior, 'behavior')}"
        f"/{_chunk_or_any(dof, 'dof')}/{StreamTopic(topic)}"
    )


def behaviour_key(robot: str, behavior: str, topic: BehaviourTopic) -> str:
    """``sonql/{robot}/{behavior}/{topic}``: what a tool's plant and the daemon exchange."""
    robot, behavior = validate_name(robot, "robot"), validate_name(behavior, "behavior")
    return f"sonql/{robot}/{behavior}/{BehaviourTopic(topic)}"


def _admin_command(command: str) -> AdminCommand:
    for known in ADMIN_COMMANDS:
        if command == known:
            return known
    raise InvalidKeyError(f"admin command {command!r} is not one of {', '.join(ADMIN_COMMANDS)}")


def admin_key(stream: StreamId, command: AdminCommand) -> str:
    """``sonql/{robot}/{behavior}/{dof}/admin/{command}``: one queryable per command."""
    return f"sonql/{stream.robot}/{stream.behavior}/{stream.dof}/admin/{_admin_command(command)}"


def admin_pattern(
    robot: str | None = None,
    behavior: str | None = None,
    dof: str | None = None,
    command: AdminCommand | None = None,
) -> str:
    """Like admin_key with ``*`` for omitted parts: one queryable can serve every command."""
    cmd = ANY if command is None else _admin_command(command)
    return (
        f"sonql/{_chunk_or_any(robot, 'robot')}/{_chunk_or_any(behavior, 'behavior')}"
        f"/{_chunk_or_any(dof, 'dof')}/admin/{cmd}"
    )


def _role(role: str) -> Role:
    for known in ROLES:
        if role == known:
            return known
    raise InvalidKeyError(f"role {role!r} is not one of {', '.join(ROLES)}")


def alive_key(robot: str, role: Role) -> str:
    """``sonql/{robot}/alive/{role}``: the liveliness token a process holds while it is up."""
    return f"sonql/{validate_name(robot, 'robot')}/alive/{_role(role)}"


def alive_pattern(robot: str | None = None, role: Role | None = None) -> str:
    """Liveliness watchers' pattern, ``*`` for omitted parts (e.g. ``sonql/r1/alive/*``)."""
    who = ANY if role is None else _role(role)
    return f"sonql/{_chunk_or_any(robot, 'robot')}/alive/{who}"


def _split(key: str, prefix: str, min_chunks: int) -> list[str]:
    chunks = key.split("/") if isinstance(key, str) else []
    if len(chunks) < min_chunks or chunks[0] != prefix:
        raise InvalidKeyError(f"{key!r} is not a {prefix}/ key")
    return chunks


def parse_plant_key(key: str) -> tuple[str, PlantTopic]:
    """``uris/r1/sensors`` → ``("r1", PlantTopic.SENSORS)``; InvalidKeyError otherwise."""
    chunks = _split(key, "uris", 3)
    robot = validate_name(chunks[1], "robot")
    suffix = "/".join(chunks[2:])
    try:
        return robot, PlantTopic(suffix)
    except ValueError:
        raise InvalidKeyError(f"{key!r}: unknown plant topic {suffix!r}") from None


def parse_stream_key(key: str) -> tuple[StreamId, StreamTopic]:
    """``sonql/r1/follow/yaw/samples`` → ``(StreamId("r1", "follow", "yaw"), SAMPLES)``."""
    chunks = _split(key, "sonql", 5)
    stream = _stream_from(chunks)
    suffix = "/".join(chunks[4:])
    try:
        return stream, StreamTopic(suffix)
    except ValueError:
        raise InvalidKeyError(f"{key!r}: unknown stream topic {suffix!r}") from None


def parse_admin_key(key: str) -> tuple[StreamId, AdminCommand]:
    """``sonql/r1/follow/yaw/admin/pause`` → ``(StreamId(...), "pause")``."""
    chunks = _split(key, "sonql", 6)
    if len(chunks) != 6 or chunks[4] != "admin":
        raise InvalidKeyError(f"{key!r} is not an admin key")
    return _stream_from(chunks), _admin_command(chunks[5])


def parse_alive_key(key: str) -> tuple[str, Role]:
    """``sonql/r1/alive/learner`` → ``("r1", "learner")``."""
    chunks = _split(key, "sonql", 4)
    if len(chunks) != 4 or chunks[2] != "alive":
        raise InvalidKeyError(f"{key!r} is not a liveliness key")
    return validate_name(chunks[1], "robot"), _role(chunks[3])


def _stream_from(chunks: list[str]) -> StreamId:
    try:
        return StreamId(chunks[1], chunks[2], chunks[3])
    except InvalidKeyError as exc:
        raise InvalidKeyError(f"{'/'.join(chunks)!r}: {exc}") from None

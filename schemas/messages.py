"""The wire messages: one pydantic model per message, each with a schema name and version.

All floats must be finite and sizes are capped (schemas.limits); see schemas.base for how
unknown fields are treated.
"""

import math
from collections.abc import Sequence
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Self

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict, Field, StringConstraints, model_validator
from pydantic_core import PydanticCustomError

from schemas.arrays import Float32Array
from schemas.base import WireModel, open_json_schema
from schemas.keys import MAX_NAME_LEN, NAME_PATTERN, AdminCommand
from schemas.limits import MAX_LAYERS, MAX_MAP_ENTRIES, MAX_TEXT_LEN, MAX_VECTOR_LEN

ENVELOPE_FIELDS = ("schema", "schema_version")
"""Map entries every encoded message carries besides its own fields."""


def _envelope_schema(schema: dict[str, Any], cls: type[Any]) -> None:
    open_json_schema(schema, cls)
    major = cls.VERSION.split(".")[0]
    schema["properties"] = {
        "schema": {"const": cls.SCHEMA, "description": "message schema name"},
        "schema_version": {
            "type": "string",
            "pattern": rf"^{major}\.[0-9]{{1,9}}$",
            "description": "MAJOR.MINOR; same major = compatible, unknown fields ignorable",
        },
        **schema["properties"],
    }
    schema["required"] = [*ENVELOPE_FIELDS, *schema.get("required", [])]


class WireMessage(WireModel):
    """A top-level message: ``SCHEMA`` names it on the wire, ``VERSION`` is ``MAJOR.MINOR``."""

    model_config = ConfigDict(json_schema_extra=_envelope_schema)

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[str] = "1.0"


Stamp = Annotated[float, Field(ge=0, description="simulated time, s")]
Count = Annotated[int, Field(ge=0, le=2**63 - 1)]
Name = Annotated[str, StringConstraints(pattern=rf"^{NAME_PATTERN}$", max_length=MAX_NAME_LEN)]
Text = Annotated[str, Field(max_length=MAX_TEXT_LEN)]
Vector = Annotated[list[float], Field(max_length=MAX_VECTOR_LEN)]
SpecValue = (
    bool
    | int
    | float
    | Annotated[str, Field(max_length=MAX_TEXT_LEN)]
    | list[int]
    | list[float]
    | None
)
PerDof = Annotated[
    dict[Name, float],
    Field(max_length=MAX_MAP_ENTRIES, description="keyed by DOF name: x (surge), yaw"),
]


def _array_size(message: str, **context: Any) -> PydanticCustomError:
    return PydanticCustomError("array_size", message, context)


# --------------------------------------------------------------------------- plant (uris/...)


class DofMeasurement(WireModel):
    """The target as seen in the forward camera image, along one DOF."""

    position: float = Field(
        ge=-1, le=1, description="normalised image position (error to the set-point), [-1, 1]"
    )
    velocity: float = Field(description="rate of position, normalised units/s")


class Pose2D(WireModel):
    """A horizontal pose in the tank frame (origin at the tank centre)."""

    x: float = Field(description="m")
    y: float = Field(description="m")
    yaw: float = Field(description="heading, rad, counter-clockwise from the tank x axis")


class TargetPosition(WireModel):
    """Where the target really is, tank frame."""

    x: float = Field(description="m")
    y: float = Field(description="m")
    z: float | None = Field(default=None, description="depth, m (down positive); None if 2-D")


class SensorReading(WireMessage):
    """Plant → daemon on ``uris/{robot}/sensors``, once per plant sample."""

    SCHEMA = "uris.sensor_reading"

    seq: Count = Field(description="increments by one per reading")
    stamp: Stamp
    target_visible: bool
    dofs: dict[Name, DofMeasurement] = Field(
        max_length=MAX_MAP_ENTRIES, description="image measurements keyed by DOF: x, yaw"
    )
    vehicle_velocity: PerDof = Field(description="measured: x in m/s (surge), yaw in rad/s")
    applied_setpoints: PerDof = Field(
        description="velocity set-points actually executed, after saturation (m/s, rad/s)"
    )
    pose: Pose2D | None = Field(default=None, description="tank localisation, if available")


class VelocityCommand(WireMessage):
    """Daemon → plant on ``uris/{robot}/cmd/velocity``; the plant stops it after ``ttl``."""

    SCHEMA = "uris.velocity_command"

    seq: Count
    stamp: Stamp
    setpoints: PerDof = Field(description="velocity set-points: x in m/s (surge), yaw in rad/s")
    ttl: float = Field(gt=0, description="time-to-live, s; past stamp+ttl the plant zeroes it")
    source: Text = Field(description="who commands, e.g. the behaviour name")


class GroundTruth(WireMessage):
    """Plant → dashboard on ``uris/{robot}/truth``: what the controller cannot see."""

    SCHEMA = "uris.ground_truth"

    stamp: Stamp
    vehicle: Pose2D
    vehicle_velocity: PerDof = Field(description="true: x in m/s (surge), yaw in rad/s")
    target: TargetPosition
    tank_radius: float = Field(gt=0, description="m")
    camera_fov: float = Field(gt=0, le=2 * math.pi, description="horizontal field of view, rad")


# ------------------------------------------------------------------------- learning (sonql/...)


class LearningSample(WireMessage):
    """Daemon → learner on ``.../samples``: one transition (s, a, r, s')."""

    SCHEMA = "sonql.learning_sample"

    seq: Count = Field(description="monotonic per stream; gaps tell the learner what it missed")
    stamp: Stamp
    state: Vector = Field(min_length=1)
    action: float = Field(description="the action EXECUTED (not merely proposed)")
    reward: float
    next_state: Vector = Field(min_length=1)
    terminal: bool = False

    @model_validator(mode="after")
    def _same_dims(self) -> Self:
        if len(self.next_state) != len(self.state):
            raise _array_size(
                "next_state has {got} values, state has {expected}",
                got=len(self.next_state),
                expected=len(self.state),
            )
        return self


class Layer(WireModel):
    """One affine layer, ``y = weight @ x + bias``."""

    weight: Float32Array = Field(description="shape (out, in)")
    bias: Float32Array = Field(description="shape (out,)")

    @model_validator(mode="after")
    def _shapes(self) -> Self:
        if len(self.weight.shape) != 2 or self.bias.shape != self.weight.shape[:1]:
            raise _array_size(
                "weight shape {weight} and bias shape {bias} are not (out, in) and (out,)",
                weight=self.weight.shape,
                bias=self.bias.shape,
            )
        return self


class Weights(WireMessage):
    """Learner → daemon on ``.../weights``: the Q-network, tanh hidden layers, linear output."""

    SCHEMA = "sonql.weights"

    version: int = Field(ge=1, le=2**63 - 1, description="increases with every publication")
    stamp: Stamp = Field(description="sim time of the newest sample the learner had taken in, s")
    layers: list[Layer] = Field(min_length=1, max_length=MAX_LAYERS)
    samples_seen: Count
    db_size: Count

    @model_validator(mode="after")
    def _chain(self) -> Self:
        for i in range(1, len(self.layers)):
            fan_in = self.layers[i].weight.shape[1]
            fan_out = self.layers[i - 1].weight.shape[0]
            if fan_in != fan_out:
                raise _array_size(
                    "layer {i} takes {fan_in} inputs, layer {prev} gives {fan_out}",
                    i=i,
                    prev=i - 1,
                    fan_in=fan_in,
                    fan_out=fan_out,
                )
        return self

    @classmethod
    def from_arrays(
        cls,
        layers: Sequence[tuple[npt.ArrayLike, npt.ArrayLike]],
        *,
        version: int,
        stamp: float,
        samples_seen: int,
        db_size: int,
    ) -> Self:
        """Build from ``[(weight (out, in), bias (out,)), ...]``, numpy or detached torch arrays."""
        return cls(
            version=version,
            stamp=stamp,
            layers=[
                Layer(weight=Float32Array.from_numpy(w), bias=Float32Array.from_numpy(b))
                for w, b in layers
            ],
            samples_seen=samples_seen,
            db_size=db_size,
        )

    def to_arrays(self) -> list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]:
        """``[(weight, bias), ...]`` as fresh float32 arrays, ready for a numpy forward pass."""
        return [(layer.weight.to_numpy(), layer.bias.to_numpy()) for layer in self.layers]


class Mode(StrEnum):
    """Telemetry modes known today. The wire field is a plain name: later minors may add modes."""

    LEARNING = "learning"
    GREEDY = "greedy"
    PAUSED = "paused"
    STALE_SENSOR = "stale_sensor"
    NO_WEIGHTS = "no_weights"
    OVERRIDE = "override"


class Telemetry(WireMessage):
    """Daemon → anyone on ``.../telemetry``, one per control tick."""

    SCHEMA = "sonql.telemetry"

    tick: Count
    stamp: Stamp
    state: Vector = Field(description="the state the action was chosen in; empty if none")
    proposed_action: float | None = Field(description="what the policy proposed; None if none")
    executed_action: float | None = Field(description="what was executed; None if nothing")
    reward: float | None = Field(description="reward for the last transition; None on the first")
    avg_reward_20: float | None = Field(description="mean reward over the last 20 ticks")
    epsilon: float = Field(ge=0, le=1, description="exploration probability in use")
    weights_version: Count = Field(description="version of the weights acting; 0 = none yet")
    lateness: float = Field(description="tick start minus its deadline, s (wall clock)")
    mode: Name = Field(description="learning, greedy, paused, stale_sensor, no_weights, override…")
    reason: Text = Field(description="why this mode, for people")
    rejections: dict[Text, Count] = Field(
        default_factory=dict,
        max_length=MAX_MAP_ENTRIES,
        description="messages rejected so far, counted per 'key:reason'",
    )
    learner_alive: bool


class LearnerStats(WireMessage):
    """Learner → anyone on ``.../learner/stats``, a few times a second."""

    SCHEMA = "sonql.learner_stats"

    stamp: Stamp = Field(description="sim time of the newest sample the learner had taken in, s")
    td_loss: Annotated[float, Field(ge=0)] | None = Field(
        description="mean squared TD error; None before the first sweep"
    )
    sweeps_per_s: float = Field(ge=0, description="database sweeps per wall-clock second")
    db_size: Count
    samples_received: Count
    samples_missed: Count = Field(description="sequence gaps seen on the samples stream")
    weights_version: Count = Field(description="last weights version published; 0 = none")
    iterations: Count = Field(description="learning iterations (database sweeps) so far")


class StreamSpec(WireMessage):
    """Daemon → learners on ``.../spec`` (late joiners get the last): what the stream learns.

    The one source of a stream's learning settings: a learner builds the stream's database
    and network from it, so it needs no copy of the daemon's config.
    """

    SCHEMA = "sonql.stream_spec"

    kind: Name = Field(description="the behaviour installed under this name drives the stream")
    sample_time: float = Field(gt=0, description="s between samples on the plant's clock")
    state_names: list[Text] = Field(min_length=1, max_length=MAX_VECTOR_LEN)
    action_unit: Text = ""
    sonql: dict[Name, SpecValue] = Field(
        max_length=MAX_MAP_ENTRIES,
        description="the core's SONQLConfig: the spaces (state_low, state_high, action_low, "
        "action_high, n_actions, reward_low, reward_high) and the learning settings",
    )


# ---------------------------------------------------------- the external behaviour (sonql/...)


class Observation(WireMessage):
    """A tool → daemon on ``sonql/{robot}/{behavior}/observation``, once per sample time: what
    the external behaviour's plant senses, per DOF."""

    SCHEMA = "sonql.observation"

    seq: Count = Field(description="increments by one per observation")
    stamp: Stamp
    states: dict[Name, Vector] = Field(
        max_length=MAX_MAP_ENTRIES, description="per DOF, the state to act in now"
    )
    rewards: dict[Name, float] = Field(
        max_length=MAX_MAP_ENTRIES,
        description="per DOF, the reward of the transition that ended here",
    )
    terminal: bool = Field(False, description="that transition ended the task (a goal reached)")
    end_states: dict[Name, Vector] | None = Field(
        default=None,
        max_length=MAX_MAP_ENTRIES,
        description="an episode restarted: per DOF the state the last transition ended in "
        "(`states` is the new start); none otherwise",
    )
    applied: PerDof = Field(
        default_factory=dict, description="per DOF, the action the plant really executed"
    )


class Action(WireMessage):
    """Daemon → the tool on ``sonql/{robot}/{behavior}/action``: the set-points to execute."""

    SCHEMA = "sonql.action"

    seq: Count
    stamp: Stamp = Field(description="the stamp of the observation it answers")
    actions: PerDof = Field(description="per DOF, the action to execute")
    ttl: float = Field(gt=0, description="s after stamp; past it the tool should stop acting")


# ------------------------------------------------------------------------------------ admin

Scalar = bool | int | float | Text | None


class AdminRequest(WireMessage):
    """Query payload for ``.../admin/{command}``; ``command`` repeats the key's last chunk."""

    SCHEMA = "sonql.admin_request"

    command: AdminCommand
    value: float | None = Field(default=None, description="argument: epsilon needs one in [0, 1]")

    @model_validator(mode="after")
    def _value(self) -> Self:
        if self.command == "epsilon" and (self.value is None or not 0 <= self.value <= 1):
            raise PydanticCustomError("value_error", "epsilon needs a value in [0, 1]", {})
        return self


class AdminReply(WireMessage):
    """Reply to an admin query."""

    SCHEMA = "sonql.admin_reply"

    ok: bool
    message: Text
    status: dict[Text, Scalar] = Field(default_factory=dict, max_length=MAX_MAP_ENTRIES)


MESSAGES: tuple[type[WireMessage], ...] = (
    SensorReading,
    VelocityCommand,
    GroundTruth,
    LearningSample,
    Weights,
    Telemetry,
    LearnerStats,
    AdminRequest,
    AdminReply,
    StreamSpec,
    Observation,
    Action,
)
"""Every top-level message, for export and tests."""

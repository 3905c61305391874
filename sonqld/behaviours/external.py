"""The external behaviour: a task that another process defines and simulates, over Zenoh.

sonqld knows nothing of the task but what the config's `[task.dofs.NAME]` tables say: per
DOF the state variables with their ranges, the action range and count, the reward range.
The tool (any language: the messages are msgpack maps, JSON Schema in schemas/json/) publishes
an `Observation` on `sonql/{robot}/{behavior}/observation` once per sample time (per DOF the
state to act in and the reward of the transition that ended there; an episode restart gives
the state the last transition ended in as `end_states`) and executes each `Action` that comes
back on `sonql/{robot}/{behavior}/action`. The daemon keeps the sample time (a stale
observation gives each DOF's `safe_action`, as URIS stops) or, in lock-step, acts on each
observation. `examples/centre.py` is such a tool in 80 lines; docs/behaviours.md the guide.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Self

from pydantic import Field, model_validator

from schemas import Action, BehaviourTopic, Observation, behaviour_key, validate_name
from sonqld.contract import Behaviour, DofSpec, Sensed, Strict


class ExternalDof(Strict):
    """One DOF of a task the tool defines: the spaces SONQL learns on."""

    state_names: tuple[str, ...] = Field(min_length=1, description="the state's variables")
    state_low: tuple[float, ...] = Field(min_length=1, description="lowest value of each")
    state_high: tuple[float, ...] = Field(min_length=1, description="highest value of each")
    action_low: float = Field(description="lowest action")
    action_high: float = Field(description="highest action")
    n_actions: int = Field(ge=2, le=1001, description="actions evenly over the range")
    reward_low: float = -1.0
    reward_high: float = 1.0
    action_unit: str = ""
    safe_action: float = Field(0.0, description="what the DOF does while observations are stale")

    def spec(self) -> DofSpec:
        return DofSpec(**self.model_dump())


class ExternalSettings(Strict):
    """A config file's `[task]` table for the external behaviour."""

    dofs: dict[str, ExternalDof] = Field(min_length=1, description="per DOF name")

    @model_validator(mode="after")
    def _specs(self) -> Self:
        for name, dof in self.dofs.items():
            validate_name(name, "dof")
            try:
                dof.spec()
            except ValueError as exc:
                raise ValueError(f"dofs.{name}: {exc}") from None
        return self


class External(Behaviour):
    """See the module docstring."""

    Settings = ExternalSettings
    reading_type = Observation
    settings: ExternalSettings

    def __init__(self, robot: str, behavior: str, settings: Strict) -> None:
        super().__init__(robot, behavior, settings)
        self._specs = {name: dof.spec() for name, dof in self.settings.dofs.items()}

    @property
    def dofs(self) -> dict[str, DofSpec]:
        return self._specs

    @property
    def reading_key(self) -> str:
        return behaviour_key(self.robot, self.behavior, BehaviourTopic.OBSERVATION)

    @property
    def command_key(self) -> str:
        return behaviour_key(self.robot, self.behavior, BehaviourTopic.ACTION)

    def check(self, reading: Observation) -> str | None:
        """Every DOF there, states of the right size, every value within its DOF's ranges
        (with `sonqld.core.config.RANGE_MARGIN`)."""
        for name, spec in self._specs.items():
            state = reading.states.get(name)
            if state is None or name not in reading.rewards:
                return "missing_dof"
            end = None if reading.end_states is None else reading.end_states.get(name)
            if len(state) != len(spec.state_names) or (
                reading.end_states is not None and (end is None or len(end) != len(state))
            ):
                return "state_size"
            applied = reading.applied.get(name)
            if spec.out_of_range(state, reading.rewards[name], applied) or (
                end is not None and spec.out_of_range(end)
            ):
                return "out_of_range"
        return None

    def sense(self, reading: Observation, dofs: Sequence[str]) -> dict[str, Sensed]:
        ends = reading.end_states
        return {
            name: Sensed(
                state=tuple(reading.states[name]),
                reward=reading.rewards[name],
                executed=reading.applied.get(name),
                end_state=None if ends is None else tuple(ends[name]),
                terminal=reading.terminal,
            )
            for name in dofs
        }

    def command(self, setpoints: dict[str, float], seq: int, stamp: float, ttl: float) -> Action:
        return Action(seq=seq, stamp=stamp, actions=setpoints, ttl=ttl)

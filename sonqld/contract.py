"""The behaviour contract: what sonqld needs to know of a behaviour to learn it. Pure.

A behaviour is one reactive task of one robot (URIS target following, the mountain car, a
tool's own task over Zenoh). It names its degrees of freedom and, for each, the spaces SONQL
learns on (`DofSpec`); it turns the plant's reading into one `Sensed` per DOF (state, reward
of the transition that ended there, what was executed) and the chosen set-points into the
plant's command; its guards, the coordinator's higher-priority behaviours, may override
set-points before they go out. The daemon (`sonqld.control`) drives any behaviour through
this class alone, the learner knows only the `DofSpec` the daemon publishes per stream, and
behaviours are found by name through the `sonqld.behaviours` entry points
(`sonqld.behaviours.find`), so a package of one's own adds one without touching sonqld.

This module imports numpy, pydantic and the wire messages only: a behaviour module that
imports a simulator, torch or gymnasium would drag them onto the robot's daemon.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict

from schemas import WireMessage, validate_name
from sonqld.core.config import within


class Strict(BaseModel):
    """Config tables: unknown keys are errors, values are frozen once loaded."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoSettings(Strict):
    """The settings of a behaviour that has none."""


@dataclass(frozen=True, slots=True)
class DofSpec:
    """What one DOF's learning stream is: its state variables, actions and reward, with ranges.

    The ranges double as the scalings to [-1, 1] that SONQL applies (`SONQLConfig`), and as
    the bounds a message on the stream may reach (`MARGIN` of the span beyond them).
    """

    state_names: tuple[str, ...]
    state_low: tuple[float, ...]
    state_high: tuple[float, ...]
    action_low: float
    action_high: float
    n_actions: int
    """The discretisation the max over actions and the policy use."""
    reward_low: float = -1.0
    reward_high: float = 1.0
    action_unit: str = ""
    safe_action: float = 0.0
    """What the DOF does while the readings are stale (URIS: zero velocity)."""

    def __post_init__(self) -> None:
        n = len(self.state_names)
        if not n or len(self.state_low) != n or len(self.state_high) != n:
            raise ValueError(
                f"a DOF needs one (name, low, high) per state variable: {n} names, "
                f"{len(self.state_low)} lows, {len(self.state_high)} highs"
            )
        if not all(lo < hi for lo, hi in zip(self.state_low, self.state_high, strict=True)):
            raise ValueError(
                f"state ranges must have low < high: {self.state_low}, {self.state_high}"
            )
        if not self.action_low < self.action_high or self.n_actions < 2:
            raise ValueError("a DOF needs action_low < action_high and at least 2 actions")
        if not self.reward_low < self.reward_high:
            raise ValueError("a DOF needs reward_low < reward_high")
        if not self.action_low <= self.safe_action <= self.action_high:
            raise ValueError(
                f"safe_action {self.safe_action} lies outside the action range "
                f"[{self.action_low}, {self.action_high}]"
            )

    def out_of_range(
        self, state: Sequence[float] = (), reward: float | None = None, action: float | None = None
    ) -> bool:
        """Whether a value lies beyond its range by more than RANGE_MARGIN of the span (or is
        NaN): what a plant cannot have measured (`sonqld.core.config.within`)."""
        return not (
            within(state, self.state_low, self.state_high)
            and within(() if reward is None else (reward,), (self.reward_low,), (self.reward_high,))
            and within(() if action is None else (action,), (self.action_low,), (self.action_high,))
        )

    def spaces(self) -> dict[str, Any]:
        """The `SONQLConfig` fields this spec sets (the rest are the stream's learning settings)."""
        return {
            "state_low": self.state_low,
            "state_high": self.state_high,
            "action_low": self.action_low,
            "action_high": self.action_high,
            "n_actions": self.n_actions,
            "reward_low": self.reward_low,
            "reward_high": self.reward_high,
        }


SPACE_FIELDS = ("state_low", "state_high", "action_low", "action_high", "n_actions")
"""`SONQLConfig` fields a behaviour's `DofSpec` fixes (with the reward range)."""


@dataclass(frozen=True, slots=True)
class Sensed:
    """One DOF's view of one reading."""

    state: tuple[float, ...]
    """The state the next action is chosen in."""
    reward: float
    """The reward of the transition that ended at this reading."""
    executed: float | None = None
    """What the plant says it executed of the last command (saturation, time-outs); None:
    what the daemon sent is taken as executed."""
    learn: bool = True
    """False: the transition ending here is not learnt (its reward still counts)."""
    end_state: tuple[float, ...] | None = None
    """The episode restarted: the last transition ended in this state, not in `state`."""
    terminal: bool = False
    """The transition ended the task (nothing to bootstrap from)."""


class Behaviour(ABC):
    """One robot's behaviour, stateful across ticks (see the module docstring).

    Subclasses set `Settings` (their own config table, `[task]` in a config file) and
    `reading_type`; the daemon builds one per robot with `Behaviour.build`.
    """

    Settings: ClassVar[type[Strict]] = NoSettings
    reading_type: ClassVar[type[WireMessage]]
    """The message the plant sends each sample time; it has `seq` and `stamp` fields."""
    live_settings: ClassVar[tuple[str, ...]] = ()
    """Dotted paths (fnmatch patterns) of `Settings` a running daemon takes over on SIGHUP."""

    def __init__(self, robot: str, behavior: str, settings: Strict) -> None:
        self.robot = validate_name(robot, "robot")
        self.behavior = validate_name(behavior, "behavior")
        self.settings = settings

    @classmethod
    def build(cls, robot: str, behavior: str, settings: dict[str, Any] | Strict) -> Self:
        """Validate `settings` against `Settings` (pydantic's error names the field)."""
        if not isinstance(settings, cls.Settings):
            settings = cls.Settings.model_validate(settings)
        return cls(robot, behavior, settings)

    @property
    @abstractmethod
    def dofs(self) -> dict[str, DofSpec]:
        """Every DOF the plant's command carries, in a fixed order."""

    @property
    @abstractmethod
    def reading_key(self) -> str:
        """Where the plant publishes `reading_type`."""

    @property
    @abstractmethod
    def command_key(self) -> str:
        """Where the daemon publishes `command`'s message."""

    def check(self, reading: Any) -> str | None:
        """Why `reading` cannot be used (a short reason for the counters), or None. Pure: the
        daemon also calls it on the last reading just before the next is due (a rehearsal
        that warms the tick's code, `daemon.realtime.rehearse`)."""
        return None

    @abstractmethod
    def sense(self, reading: Any, dofs: Sequence[str]) -> dict[str, Sensed]:
        """The state and reward of each of `dofs` at `reading` (a checked `reading_type`)."""

    def reference(self, dof: str) -> float:
        """The hand-written controller of a DOF not learnt (`controller = "reference"`),
        on the last sensed reading; default: zero."""
        return 0.0

    def guard(self, setpoints: dict[str, float]) -> dict[str, str]:
        """Override `setpoints` in place where a higher-priority behaviour says so; returns
        why, per DOF it changed. Default: no guards."""
        return {}

    def reconfigure(self, settings: Strict) -> None:
        """Take over reloaded settings that differ only in `live_settings`."""
        self.settings = settings

    def forget(self) -> None:  # noqa: B027 (an optional hook: most behaviours keep nothing)
        """The readings stopped (stale): drop what the last one said."""

    @abstractmethod
    def command(
        self, setpoints: dict[str, float], seq: int, stamp: float, ttl: float
    ) -> WireMessage:
        """The plant's command for the clamped `setpoints`, valid `ttl` s after `stamp`. Pure:
        the rehearsal also builds one (as `check`)."""

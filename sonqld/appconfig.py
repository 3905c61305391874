"""The application config shared by `sonqld run`, `sonqld learn` and `sonqld demo`.

One file describes one robot's behaviour: which behaviour (`behavior`, found by `kind` among
the `sonqld.behaviours` entry points), per DOF who drives it (SONQL, the behaviour's reference
controller or zero) and how SONQL learns it (`[dofs.NAME.learning]`, the core's
`LearningSettings`), the behaviour's own settings (`[task]`, checked by the behaviour), and
the daemon's, learner's and Zenoh's settings. The learner reads only its own tables: each
stream's spaces and learning settings reach it from the daemon (`schemas.StreamSpec`).
Unknown keys are errors; `load` names the offending field.
"""

from __future__ import annotations

import fnmatch
import json
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple, Self

from pydantic import Field, ValidationError, model_validator

from schemas import validate_name
from sonqld.behaviours import BehaviourNotFoundError, find
from sonqld.contract import Behaviour, Strict
from sonqld.core import LearningSettings, SONQLConfig

CONFIG_DIR = Path(__file__).resolve().parents[1] / "deploy" / "config"
"""The example configs of a source checkout (deploy/config/)."""


class DofConfig(Strict):
    """One degree of freedom: who drives it and, when SONQL does, how it learns."""

    controller: Literal["sonql", "reference", "zero"] = Field(
        "sonql",
        description="sonql learns it; reference: the behaviour's own controller holds it "
        "(URIS: the PD reference); zero stops it",
    )
    explore_hold: int = Field(
        1,
        ge=1,
        le=100,
        description="ticks each random action is held for (the paper: 1); runs start so that a "
        "share ε of all actions stays random. A plant slower than one tick barely feels a "
        "one-tick random action, so its effect is hard to learn",
    )
    learning: LearningSettings = Field(
        default_factory=LearningSettings,
        description="the core's settings: network, γ, ε, τ, update rule and extras",
    )


class RealtimeConfig(Strict):
    """Scheduling of the daemon process (threads started after it inherit it, zenoh's too)."""

    policy: Literal["fifo", "rr", "other"] = "fifo"
    priority: int = Field(20, ge=1, le=99)
    lock_memory: bool = Field(True, description="mlockall, where allowed")
    spin: float = Field(
        0.002,
        ge=0,
        le=0.05,
        description="wall s before each reading's expected arrival at which the daemon stops "
        "sleeping and waits for it (sleep alone wakes ms late under load); the plant of "
        "`sonqld demo` spins as long before each frame",
    )
    wait: float = Field(
        0.005,
        gt=0,
        description="wall s past a reading's expected arrival that its tick still waits for it "
        "(at most half a period with `spin`); a later reading is used by the next tick",
    )
    cpus: (
        Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] | Literal["one", "any"]
    ) = Field(
        "one",
        description="CPUs the daemon and all its threads run on (sched_setaffinity), e.g. "
        '[1]; "one": the CPU it starts on, once real-time scheduling is granted (the '
        "reading's Zenoh thread then finds the caches the rehearsal warmed, and at real-time "
        'priority nothing of normal priority holds it up there; without it, any CPU); "any": '
        "wherever the kernel puts them",
    )
    rehearse: float = Field(
        0.0006,
        ge=0,
        le=0.05,
        description="wall s before a reading's expected arrival at which the daemon rehearses "
        "the tick's pure work on the last reading (decode, checks, a sample, forward pass, "
        "ε-greedy choice, a command, encode), so "
        "the tick finds it in the caches (on a VM a call idle 10 ms costs ≈ 10× a warm one); "
        "0: never",
    )


class DaemonConfig(Strict):
    lock_step: bool = Field(
        False,
        description="after publishing a sample, wait for the weights trained on it before "
        "acting (deterministic tests; never on a robot)",
    )
    lock_step_timeout: float = Field(5.0, gt=0, description="wall s to wait for those weights")
    stale_after: float = Field(2.0, gt=0, description="sample times without a reading → stale")
    command_ttl: float = Field(2.5, gt=0, description="command time-to-live, in sample times")
    time_scale: float = Field(
        1.0, gt=0, description="sim s per wall s: the tick period is sample_time / time_scale"
    )
    seed: int = 0
    realtime: RealtimeConfig = RealtimeConfig()


class LearnerConfig(Strict):
    streams: str | None = Field(
        None,
        description="key expression of the samples to learn from; default "
        "sonql/{robot}/{behavior}/*/samples (wildcards serve several DOFs and robots)",
    )
    sweeps_per_sample: int | None = Field(
        None,
        ge=1,
        description="exactly this many sweeps per received sample (weights no more often "
        "than publish_period); None: sweep continuously with all spare CPU",
    )
    pool: Literal["robot", "fleet"] = Field(
        "robot",
        description="robot: one database and network per stream (robot, behaviour, DOF); "
        "fleet: one per behaviour and DOF, fed by every robot that learns it with the same "
        "settings, its weights going back to all of them",
    )
    publish_period: float = Field(0.1, ge=0, description="wall s between weight publications")
    stats_period: float = Field(1.0, gt=0, description="wall s between learner stats")
    device: str = Field("cpu", description="torch device, e.g. cuda or cuda:1")
    threads: int = Field(1, ge=1, description="torch intra-op threads")
    seed: int = 0
    checkpoint_dir: str | None = Field(
        None,
        description="where checkpoints go; default $STATE_DIRECTORY (systemd), else none",
    )
    checkpoint_period: float = Field(30.0, gt=0, description="wall s between checkpoints")
    checkpoint_keep: int = Field(3, ge=1, description="checkpoint generations kept")


class ZenohConfig(Strict):
    config_file: str | None = Field(None, description="a zenoh json5 file, used as it is")
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()


class AppConfig(Strict):
    robot: str = "uris1"
    behavior: str = Field(
        "target_following", description="the behaviour's name in keys (sonql/ROBOT/BEHAVIOR/...)"
    )
    kind: str | None = Field(
        None,
        description="the installed behaviour (a `sonqld.behaviours` entry point) this one is; "
        "default: `behavior`. Two behaviours of one kind need two names",
    )
    sample_time: float = Field(0.3, gt=0, description="s, simulated")
    dofs: dict[str, DofConfig] = Field(
        default_factory=dict, description="per DOF; one not listed is held at zero"
    )
    task: dict[str, Any] = Field(
        default_factory=dict, description="the behaviour's own settings (its `Settings` model)"
    )
    daemon: DaemonConfig = DaemonConfig()
    learner: LearnerConfig = LearnerConfig()
    zenoh: ZenohConfig = ZenohConfig()

    @model_validator(mode="after")
    def _names(self) -> Self:
        validate_name(self.robot, "robot")
        validate_name(self.behavior, "behavior")
        for dof in self.dofs:
            validate_name(dof, "dof")
        return self

    def dof(self, dof: str) -> DofConfig:
        """A DOF's config; one not listed is held at zero."""
        listed = self.dofs.get(dof)  # not .get(dof, DofConfig(...)): that builds one a call
        return listed if listed is not None else _ZERO

    def behaviour(self) -> Behaviour:
        """The behaviour this config describes, its `[task]` checked by it; a ConfigError
        names what is wrong (not installed, a bad setting, a DOF it does not have)."""
        name = self.kind or self.behavior
        try:
            behaviour = find(name).build(self.robot, self.behavior, self.task)
        except BehaviourNotFoundError as exc:
            raise ConfigError(str(exc)) from exc
        except ValidationError as exc:
            raise ConfigError(f"task: {_first_error(exc)} (behaviour {name!r})") from exc
        except ValueError as exc:
            raise ConfigError(f"behaviour {name!r}: {exc}") from exc
        unknown = sorted(set(self.dofs) - set(behaviour.dofs))
        if unknown:
            raise ConfigError(
                f"dofs.{unknown[0]}: behaviour {name!r} has no such DOF "
                f"(its DOFs: {', '.join(behaviour.dofs)})"
            )
        for dof in self.learnt(behaviour):
            try:
                self.sonql(behaviour, dof)
            except ValidationError as exc:
                raise ConfigError(f"dofs.{dof}.learning: {_first_error(exc)}") from exc
        return behaviour

    def learnt(self, behaviour: Behaviour) -> list[str]:
        """The DOFs SONQL learns, in the behaviour's order."""
        return [d for d in behaviour.dofs if self.dof(d).controller == "sonql"]

    def sonql(self, behaviour: Behaviour, dof: str) -> SONQLConfig:
        """The core's config of one learnt DOF: the behaviour's spaces, the file's settings."""
        spaces = behaviour.dofs[dof].spaces()
        return SONQLConfig(**spaces, **self.dof(dof).learning.model_dump())


_ZERO = DofConfig(controller="zero")


LIVE_FIELDS = (
    "dofs.*.learning.epsilon",
    "learner.publish_period",
    "learner.stats_period",
    "learner.checkpoint_period",
)
"""Dotted config paths (fnmatch patterns) a running process takes over on SIGHUP; the
behaviour adds its own under `task.` (`Behaviour.live_settings`)."""


DAEMONS = ("dofs.", "task.", "daemon.")
"""The tables only the daemon reads (the learner's reload leaves them be)."""


class Change(NamedTuple):
    """One config value a reload changed."""

    path: str
    old: object
    new: object

    def __str__(self) -> str:
        return f"{self.path}: {self.old} -> {self.new}"


def _flat(data: object, prefix: str = "") -> dict[str, object]:
    if isinstance(data, dict) and data:
        out: dict[str, object] = {}
        for k, v in data.items():
            out |= _flat(v, f"{prefix}{k}.")
        return out
    return {prefix.removesuffix("."): data}


def live_update(
    old: AppConfig, new: AppConfig, behaviour: Behaviour | None = None
) -> tuple[AppConfig, list[Change], list[str]]:
    """`old` with the live fields that differ in `new` taken over: (config, applied, ignored).

    Live are LIVE_FIELDS and, for the daemon (`behaviour` given), the behaviour's
    `live_settings` under `task.`, both tasks compared with the behaviour's defaults filled
    in. The learner (no `behaviour`) has no say in the daemon's tables (`dofs`, `task`,
    `daemon`): their changes are neither applied nor listed. `ignored` lists the changed
    paths that need a restart.
    """
    live = list(LIVE_FIELDS)
    before, after = old.model_dump(mode="json"), new.model_dump(mode="json")
    if behaviour is not None:
        live += [f"task.{f}" for f in behaviour.live_settings]
        for data in (before, after):
            data["task"] = behaviour.Settings.model_validate(data["task"]).model_dump(mode="json")
    a, b = _flat(before), _flat(after)
    merged = before
    applied, ignored = [], []
    for path in sorted(set(a) | set(b)):
        if a.get(path) == b.get(path) or (behaviour is None and path.startswith(DAEMONS)):
            continue
        if path in a and path in b and any(fnmatch.fnmatchcase(path, p) for p in live):
            node = merged
            *parents, leaf = path.split(".")
            for part in parents:
                node = node[part]
            node[leaf] = b[path]
            applied.append(Change(path, a[path], b[path]))
        else:
            ignored.append(path)
    return AppConfig.model_validate(merged), applied, ignored


class ConfigError(ValueError):
    """An unreadable or invalid config file; the message names the field."""


def load(path: str | Path, overrides: dict[str, object] | None = None) -> AppConfig:
    """Read a `.toml` or `.json` AppConfig; `overrides` are merged over its top-level tables."""
    p = Path(path)
    try:
        text = p.read_text()
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{p}: {exc}") from exc
    for key, value in (overrides or {}).items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    try:
        return AppConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{p}: {_first_error(exc)}") from exc


def _first_error(exc: ValidationError) -> str:
    """`field.path: what to fix` for the first of pydantic's errors."""
    first = exc.errors()[0]
    field = ".".join(str(part) for part in first["loc"]) or "(top level)"
    fix = first["msg"]
    if first["type"] == "extra_forbidden":
        fix = "unknown field: remove it or fix its spelling (sonqld's fields: docs/operations.md)"
    return f"{field}: {fix}"

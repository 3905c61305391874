"""The application config shared by `sonqld run`, `sonqld learn` and `sonqld demo`.

One file describes one robot's behaviour: per DOF who controls it (SONQL, the PD reference or
zero), the SONQL hyper-parameters, the task (state scaling, reward regions), the wall guard,
and the daemon's, learner's and Zenoh's settings. Daemon and learner read the same `[dofs]`
table, so the network shape the learner trains is the one the daemon validates. Unknown keys
are errors; `load` names the offending field.
"""

from __future__ import annotations

import fnmatch
import json
import tomllib
from pathlib import Path
from typing import Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from plant_sim.uris.config import ControllerConfig, Dof, RewardConfig, StateConfig
from plant_sim.uris.pd import DEFAULT_GAINS
from schemas import validate_name
from sonqld.core import SONQLConfig

CONFIG_DIR = Path(__file__).resolve().parents[1] / "deploy" / "config"
"""The example configs of a source checkout (deploy/config/)."""

_SETPOINT_LIMITS = {Dof.X: ControllerConfig().surge_limit, Dof.YAW: ControllerConfig().yaw_limit}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DofConfig(_Strict):
    """One degree of freedom: who drives it and, when SONQL does, with which settings."""

    controller: Literal["sonql", "pd", "zero"] = Field(
        "sonql", description="sonql learns it; pd holds it with the reference; zero stops it"
    )
    setpoint_limit: float | None = Field(
        None, gt=0, description="actions span ± this (m/s, rad/s); default: the plant's clip"
    )
    n_actions: int = Field(21, ge=2, le=1001)
    hidden: tuple[int, ...] = Field((6,), min_length=1, max_length=2)
    gamma: float = Field(0.9, ge=0, lt=1)
    epsilon: float = Field(0.3, ge=0, le=1)
    explore_hold: int = Field(
        1,
        ge=1,
        le=100,
        description="ticks each random action is held for (the paper: 1); runs start so that a "
        "share ε of all actions stays random. A plant slower than one tick barely feels a "
        "one-tick random action, so its effect is hard to learn",
    )
    density: float = Field(0.3, gt=0, description="τ on normalised (s, a, r)")
    learn_lost: bool = Field(
        True,
        description="learn from transitions that start or end with the target unseen (the "
        "paper: every transition). The camera reports a lost target at the edge of its last "
        "sign, a placeholder rather than the DOF's state; and on x the lost-target guard, not "
        "the learnt policy, drives the surge while it is lost",
    )
    update: Literal["batch", "sequential"] = "sequential"
    learning_rate: float = Field(0.1, gt=0, description="α per sample (summed TD error)")
    averaging: float = Field(0.0, ge=0, lt=1)
    value_scale: float = Field(
        1.0, gt=0, le=1, description="k: the network learns k·Q (see SONQLConfig.value_scale)"
    )
    mirror: bool = Field(
        False, description="also learn from each sample's mirror image (-s, -a, r, -s')"
    )
    clip_targets: bool = Field(
        False, description="clip TD targets to what the bounded reward allows (SONQLConfig)"
    )
    action_gap: float = Field(
        0.0, ge=0, lt=1, description="β: advantage learning's target (SONQLConfig.action_gap)"
    )
    n_step: int = Field(
        1, ge=1, le=10, description="learn n-step returns (SONQLConfig.n_step); 1: the paper"
    )
    pd_kp: float | None = Field(
        None, description="PD gain per unit image position; default plant_sim's tuned one"
    )

    def limit(self, dof: Dof) -> float:
        return self.setpoint_limit if self.setpoint_limit is not None else _SETPOINT_LIMITS[dof]

    def kp(self, dof: Dof) -> float:
        return self.pd_kp if self.pd_kp is not None else DEFAULT_GAINS[dof].kp

    def sonql(self, dof: Dof) -> SONQLConfig:
        """The core's config: state (position, velocity) in [-1, 1], actions over ± limit."""
        limit = self.limit(dof)
        return SONQLConfig(
            state_low=(-1.0, -1.0),
            state_high=(1.0, 1.0),
            action_low=-limit,
            action_high=limit,
            n_actions=self.n_actions,
            hidden=self.hidden,
            gamma=self.gamma,
            epsilon=self.epsilon,
            density=self.density,
            update=self.update,
            learning_rate=self.learning_rate,
            averaging=self.averaging,
            value_scale=self.value_scale,
            mirror=self.mirror,
            clip_targets=self.clip_targets,
            action_gap=self.action_gap,
            n_step=self.n_step,
        )


class WallConfig(_Strict):
    """The fixed "keep off the walls" behaviour, above the learnt one in priority."""

    enabled: bool = True
    tank_radius: float = Field(2.25, gt=0, description="m, from the tank centre")
    margin: float = Field(0.45, ge=0, description="m: closer to the wall than this, guard")


class LostConfig(_Strict):
    """The fixed behaviour while the target is not seen, above the learnt ones in priority.

    A lost target gives no distance: its X state reads as the edge it was last seen on, which
    for a target that left the image sideways is either edge by chance. The PD reference stops
    surging then; with this on, so does the learnt X. With `search` the learnt yaw, too, does
    what the PD reference does: it turns towards the side the target was last seen on.
    """

    enabled: bool = True
    search: bool = Field(
        False,
        description="while the target is lost, turn at the full yaw rate towards the side it "
        "was last seen on (the PD reference's search); off, the yaw controller keeps driving",
    )


class RealtimeConfig(_Strict):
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


class DaemonConfig(_Strict):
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


class LearnerConfig(_Strict):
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


class ZenohConfig(_Strict):
    config_file: str | None = Field(None, description="a zenoh json5 file, used as it is")
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()


class AppConfig(_Strict):
    robot: str = "uris1"
    behavior: str = "target_following"
    sample_time: float = Field(0.3, gt=0, description="s, simulated")
    dofs: dict[Dof, DofConfig] = Field(
        default_factory=lambda: {Dof.YAW: DofConfig(), Dof.X: DofConfig(controller="pd")}
    )
    state: StateConfig = StateConfig()
    reward: RewardConfig = RewardConfig()
    wall: WallConfig = WallConfig()
    lost: LostConfig = LostConfig()
    daemon: DaemonConfig = DaemonConfig()
    learner: LearnerConfig = LearnerConfig()
    zenoh: ZenohConfig = ZenohConfig()

    @model_validator(mode="after")
    def _names(self) -> Self:
        validate_name(self.robot, "robot")
        validate_name(self.behavior, "behavior")
        return self

    def learnt(self) -> list[Dof]:
        """The DOFs SONQL learns, in a fixed order."""
        return [d for d in Dof if d in self.dofs and self.dofs[d].controller == "sonql"]

    def dof(self, dof: Dof) -> DofConfig:
        """A DOF's config; one not listed is held at zero."""
        listed = self.dofs.get(dof)  # not .get(dof, DofConfig(...)): that builds one a call
        return listed if listed is not None else DofConfig(controller="zero")


LIVE_FIELDS = (
    "dofs.*.epsilon",
    "reward.*",
    "learner.publish_period",
    "learner.stats_period",
    "learner.checkpoint_period",
)
"""Dotted config paths (fnmatch patterns) a running process takes over on SIGHUP."""


def _flat(data: object, prefix: str = "") -> dict[str, object]:
    if isinstance(data, dict) and data:
        out: dict[str, object] = {}
        for k, v in data.items():
            out |= _flat(v, f"{prefix}{k}.")
        return out
    return {prefix.removesuffix("."): data}


def live_update(old: AppConfig, new: AppConfig) -> tuple[AppConfig, list[str], list[str]]:
    """`old` with the LIVE_FIELDS that differ in `new` taken over: (config, applied, ignored).

    `applied` reads "path: old -> new"; `ignored` lists changed paths that need a restart.
    """
    a, b = _flat(old.model_dump(mode="json")), _flat(new.model_dump(mode="json"))
    merged = old.model_dump(mode="json")
    applied, ignored = [], []
    for path in sorted(set(a) | set(b)):
        if a.get(path) == b.get(path):
            continue
        if path in a and path in b and any(fnmatch.fnmatchcase(path, p) for p in LIVE_FIELDS):
            node = merged
            *parents, leaf = path.split(".")
            for part in parents:
                node = node[part]
            node[leaf] = b[path]
            applied.append(f"{path}: {a[path]} -> {b[path]}")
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
        first = exc.errors()[0]
        field = ".".join(str(part) for part in first["loc"]) or "(top level)"
        fix = first["msg"]
        if first["type"] == "extra_forbidden":
            fix = (
                "unknown field: remove it or fix its spelling (sonqld's fields: docs/operations.md)"
            )
        raise ConfigError(f"{p}: {field}: {fix}") from exc

"""URIS target following (Carreras, Ridao & El-Fakdi, IROS 2003) on the behaviour contract.

The task: keep a target centred in the forward camera's image, in X (surge, m/s: the
target's distance) and yaw (rad/s: its bearing). Per DOF the state is the target's normalised
image position and velocity, the reward the paper's three levels on the position; the PD
reference holds a DOF that is not learnt. Two guards sit above the learnt behaviour: no surge
towards the tank wall, and no surge (optionally a search turn) while the target is lost.

The plant is `uris/{robot}/sensors` (SensorReading) and `uris/{robot}/cmd/velocity`
(VelocityCommand): the simulator (`plant-sim uris`) or the robot. Its own task definitions
(state, reward, the detection) live here, so the simulator imports them and the daemon host
needs no simulator.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from schemas import PlantTopic, SensorReading, VelocityCommand, plant_key
from sonqld.contract import Behaviour, DofSpec, Sensed, Strict
from sonqld.core.config import RANGE_MARGIN

SURGE_LIMIT = 0.3
"""Set-points are clipped to ± this (m/s) by the vehicle's low-level controller [assumed]."""
YAW_LIMIT = 0.5
"""Set-points are clipped to ± this (rad/s) [assumed]."""
IMAGE_SPEED_BOUND = 10.0
"""|image velocity| (normalised units/s) a reading may report: a finite difference of two
positions in [-1, 1] over the 0.3 s sample stays within ±6.7."""
VEHICLE_SPEED_BOUND = 5.0
"""|measured surge (m/s) or yaw rate (rad/s)| a reading may report: ten times URIS's top
speeds (≈ 0.45 m/s, 0.87 rad/s)."""


class Dof(StrEnum):
    """The two learnt degrees of freedom; their order (x, yaw) indexes every per-DOF pair."""

    X = "x"
    YAW = "yaw"

    @property
    def axis(self) -> int:
        return AXIS[self]


AXIS = {Dof.X: 0, Dof.YAW: 1}
"""Each DOF's index in the per-DOF pairs (a dict look-up: the tick reads it often)."""
DOF = {d.value: d for d in Dof}
"""The DOFs by name (`Dof(name)` is a slower way to the same member)."""
X, YAW = Dof.X.value, Dof.YAW.value
"""The DOFs' names as plain strings, the keys of the readings' and set-points' maps."""


@dataclass(frozen=True, slots=True)
class Detection:
    """One vision report: (x, yaw) pairs, position in [-1, 1], velocity in units/s."""

    visible: bool
    position: tuple[float, float]
    velocity: tuple[float, float]


class StateConfig(Strict):
    """How a DOF's learnt state (image position, image velocity) is normalised to [-1, 1]."""

    velocity_scale_x: float = Field(
        0.5,
        gt=0,
        description="[assumed] X image velocity (1/s) that maps to ±1; full surge ≈ 0.75.",
    )
    velocity_scale_yaw: float = Field(
        1.0,
        gt=0,
        description="[assumed] yaw image velocity (1/s) that maps to ±1; full yaw rate ≈ 0.9.",
    )

    blind_velocity: Literal["zero", "ego"] = Field(
        "zero",
        description="[assumed] the image velocity a learner sees when the camera cannot measure"
        " it (target lost, or its position saturated at the image edge): zero (what the camera"
        " reports), or ego: the image motion the vehicle's own measured velocity causes, so that"
        " moving towards a lost target and moving away from it are different states.",
    )
    saturation: float = Field(
        0.97,
        gt=0,
        le=1,
        description="[assumed] |image position| at or beyond which the position is taken as"
        " clipped (1 minus three times the position noise): its finite difference is noise.",
    )
    ego_gain_x: float = Field(
        1.25,
        ge=0,
        description="[physics] X image position change per metre of surge: 1/distance_scale"
        " (a target ahead gets nearer by the distance the vehicle moves).",
    )
    ego_gain_yaw: float = Field(
        2.31,
        ge=0,
        description="[physics] yaw image position change per radian of turn at the image edge:"
        " d(tan b / tan(fov/2))/db at b = fov/2 = 1/(sin 30° cos 30°).",
    )

    def velocity_scale(self, dof: Dof) -> float:
        return self.velocity_scale_x if dof is Dof.X else self.velocity_scale_yaw

    def ego_gain(self, dof: Dof) -> float:
        return self.ego_gain_x if dof is Dof.X else self.ego_gain_yaw


class RewardConfig(Strict):
    """The paper's three-level reward on one DOF's image position."""

    good: float = Field(
        0.2, gt=0, le=1, description="[assumed] |position| ≤ good → +1 (target centred)."
    )
    bad: float = Field(
        0.6,
        gt=0,
        le=1,
        description="[assumed] |position| ≥ bad or target lost → -1; 0 in between.",
    )

    @model_validator(mode="after")
    def _ordered(self) -> RewardConfig:
        if self.good >= self.bad:
            raise ValueError(f"reward.good ({self.good}) must be below reward.bad ({self.bad})")
        return self


def state(
    det: Detection, dof: Dof, cfg: StateConfig, ego_velocity: float | None = None
) -> tuple[float, float]:
    """(image position, image velocity) of one DOF, both in [-1, 1]: the paper's state.

    With `ego_velocity` (the vehicle's measured surge, m/s, or yaw rate, rad/s, on this DOF)
    and `cfg.blind_velocity` "ego", a velocity the camera cannot measure (target lost, or its
    position clipped at the image edge, where the camera reports 0 or noise) is replaced by the
    image motion the vehicle's own motion causes for a still target: -gain · ego velocity.
    Without it every lost sample is the same state whatever the vehicle does, so the learner
    cannot tell turning back towards the target from turning away.
    """
    axis = AXIS[dof]
    position = det.position[axis]
    velocity = det.velocity[axis]
    if ego_velocity is not None and cfg.blind_velocity != "zero" and blind(det, dof, cfg):
        velocity = -cfg.ego_gain(dof) * ego_velocity
    v = velocity / (cfg.velocity_scale_x if axis == 0 else cfg.velocity_scale_yaw)
    return position, max(-1.0, min(1.0, v))


def blind(det: Detection, dof: Dof, cfg: StateConfig) -> bool:
    """Whether the camera cannot measure this DOF's image motion: lost, or clipped at an edge."""
    return not det.visible or abs(det.position[AXIS[dof]]) >= cfg.saturation


def reward(position: float, visible: bool, cfg: RewardConfig) -> float:
    """+1 when the target sits near the image centre on this DOF, -1 when far off or lost.

    `position` is one DOF's normalised image position in [-1, 1]; between the `good` and `bad`
    thresholds the reward is 0, so the learner is told "centred", "acceptable" or "failing".
    """
    if not visible:
        return -1.0
    a = abs(position)
    if a <= cfg.good:
        return 1.0
    if a >= cfg.bad:
        return -1.0
    return 0.0


@dataclass(frozen=True, slots=True)
class PdGains:
    kp: float
    """Set-point per unit of image position (m/s or rad/s)."""
    kd: float
    """Set-point per unit of normalised image velocity (the learnt state's velocity)."""


DEFAULT_GAINS = {Dof.X: PdGains(kp=1.5, kd=0.0), Dof.YAW: PdGains(kp=1.0, kd=0.0)}
"""`python -m plant_sim.uris.pd --tune` on the default config (seeds 1000-1009, not those the
figures use)."""


def pd_setpoint(
    det: Detection,
    dof: Dof,
    gains: PdGains,
    cfg: StateConfig,
    limit: float,
    grid: Sequence[float] | None,
) -> float:
    """The PD reference on one DOF: kp·position + kd·velocity, clipped to ± `limit` and
    rounded to the nearest of `grid`'s actions (ascending; None: not rounded). A lost
    target: no surge."""
    if not det.visible and dof is Dof.X:
        return 0.0
    position, velocity = state(det, dof, cfg)
    u = max(-limit, min(limit, gains.kp * position + gains.kd * velocity))
    return u if grid is None else nearest(grid, u)


def nearest(grid: Sequence[float], u: float) -> float:
    """The value of the ascending `grid` closest to `u`, the lower one of a tie (what
    `grid[np.argmin(np.abs(grid - u))]` gives, by bisection)."""
    i = bisect.bisect_left(grid, u)
    if i == 0:
        return float(grid[0])
    if i == len(grid):
        return float(grid[-1])
    below, above = grid[i - 1], grid[i]
    return float(below if u - below <= above - u else above)


class DofSettings(Strict):
    """One DOF of target following: its actions, its PD reference and what is learnt."""

    setpoint_limit: float | None = Field(
        None, gt=0, description="actions span ± this (m/s, rad/s); default: the vehicle's clip"
    )
    n_actions: int = Field(21, ge=2, le=1001, description="actions over the range (paper: 21)")
    pd_kp: float | None = Field(
        None, description="PD gain per unit image position; default the tuned one"
    )
    learn_lost: bool = Field(
        True,
        description="learn from transitions that start or end with the target unseen (the "
        "paper: every transition). The camera reports a lost target at the edge of its last "
        "sign, a placeholder rather than the DOF's state; and on x the lost-target guard, not "
        "the learnt policy, drives the surge while it is lost",
    )

    joint_reward: bool = Field(
        False,
        description="learn the lower of this DOF's reward and the other DOF's (with both "
        "learnt: a DOF whose actions lose the other's target is told so); off, its own "
        "(the paper)",
    )

    def limit(self, dof: Dof) -> float:
        if self.setpoint_limit is not None:
            return self.setpoint_limit
        return SURGE_LIMIT if dof is Dof.X else YAW_LIMIT

    def kp(self, dof: Dof) -> float:
        return self.pd_kp if self.pd_kp is not None else DEFAULT_GAINS[dof].kp


class WallConfig(Strict):
    """The fixed "keep off the walls" behaviour, above the learnt one in priority."""

    enabled: bool = True
    tank_radius: float = Field(2.25, gt=0, description="m, from the tank centre")
    margin: float = Field(0.45, ge=0, description="m: closer to the wall than this, guard")


class LostConfig(Strict):
    """The fixed behaviour while the target is not seen, above the learnt ones in priority.

    A lost target gives no distance: its X state reads as the edge it was last seen on, which
    for a target that left the image sideways is either edge by chance. The PD reference stops
    surging then; with this on, so does the learnt X. With `search` the learnt yaw, too, does
    what the PD reference does: it turns towards the side the target was last seen on.
    """

    enabled: bool = True
    off_centre: float | None = Field(
        None,
        gt=0,
        le=1,
        description="also stop surging while the target's yaw image position is at or beyond "
        "this (approaching a target off to the side pushes it out of the image); None: only "
        "while it is lost",
    )
    search: bool = Field(
        False,
        description="while the target is lost, turn at the full yaw rate towards the side it "
        "was last seen on (the PD reference's search); off, the yaw controller keeps driving",
    )


class TargetFollowingSettings(Strict):
    """A config file's `[task]` table for target following."""

    dofs: dict[Dof, DofSettings] = Field(default_factory=dict, description="per DOF")
    state: StateConfig = StateConfig()
    reward: RewardConfig = RewardConfig()
    wall: WallConfig = WallConfig()
    lost: LostConfig = LostConfig()
    exploration: Literal["independent", "exclusive"] = Field(
        "independent",
        description="with both DOFs learnt: independent, each DOF draws its random actions on "
        "its own (the paper's ε-greedy per DOF); exclusive, a DOF does not start a random run "
        "while the other is in one, so neither DOF's random action is the other's noise",
    )

    def dof(self, dof: Dof) -> DofSettings:
        listed = self.dofs.get(dof)
        return listed if listed is not None else DofSettings()


class TargetFollowing(Behaviour):
    """URIS target following: see the module docstring."""

    Settings = TargetFollowingSettings
    reading_type = SensorReading
    live_settings = ("reward.*",)
    settings: TargetFollowingSettings

    def __init__(self, robot: str, behavior: str, settings: Strict) -> None:
        super().__init__(robot, behavior, settings)
        s = self.settings
        self._specs = {
            d.value: DofSpec(
                state_names=("image_position", "image_velocity"),
                state_low=(-1.0, -1.0),
                state_high=(1.0, 1.0),
                action_low=-s.dof(d).limit(d),
                action_high=s.dof(d).limit(d),
                n_actions=s.dof(d).n_actions,
                action_unit="m/s" if d is Dof.X else "rad/s",
            )
            for d in Dof
        }
        self._grids = {
            d: np.linspace(-s.dof(d).limit(d), s.dof(d).limit(d), s.dof(d).n_actions).tolist()
            for d in Dof
        }
        self._gains = {d: PdGains(kp=s.dof(d).kp(d), kd=0.0) for d in Dof}
        self._limits = {d: s.dof(d).limit(d) for d in Dof}
        slack = 1.0 + RANGE_MARGIN
        self._setpoint_bounds = {
            name: slack * spec.action_high for name, spec in self._specs.items()
        }
        """Per DOF: the largest |applied set-point| a reading may report."""
        self.detection: Detection | None = None
        self.reading: SensorReading | None = None
        self._seen = False
        """Whether the target was visible in the last reading."""

    @property
    def dofs(self) -> dict[str, DofSpec]:
        return self._specs

    @property
    def exclusive_exploration(self) -> bool:
        """Read by the daemon's controller: at most one learnt DOF explores at a time."""
        return self.settings.exploration == "exclusive"

    @property
    def reading_key(self) -> str:
        return plant_key(self.robot, PlantTopic.SENSORS)

    @property
    def command_key(self) -> str:
        return plant_key(self.robot, PlantTopic.VELOCITY_COMMAND)

    def check(self, reading: SensorReading) -> str | None:
        """Both DOFs there, and nothing the vehicle cannot have measured: image positions
        within [-1, 1] and image velocities within ±IMAGE_SPEED_BOUND, vehicle velocities
        within ±VEHICLE_SPEED_BOUND, applied set-points within their limits, a pose inside
        twice the tank (each with `RANGE_MARGIN` of slack)."""
        measured = reading.dofs
        if X not in measured or YAW not in measured:
            return "missing_dof"
        slack = 1.0 + RANGE_MARGIN
        for m in measured.values():
            if not (abs(m.position) <= slack and abs(m.velocity) <= IMAGE_SPEED_BOUND):
                return "out_of_range"
        for v in reading.vehicle_velocity.values():
            if not abs(v) <= VEHICLE_SPEED_BOUND:
                return "out_of_range"
        bounds = self._setpoint_bounds
        for name, v in reading.applied_setpoints.items():
            if name in bounds and not abs(v) <= bounds[name]:
                return "out_of_range"
        pose, tank = reading.pose, self.settings.wall.tank_radius
        if pose is not None and not math.hypot(pose.x, pose.y) <= 2.0 * tank:
            return "out_of_range"
        return None

    def sense(self, reading: SensorReading, dofs: Sequence[str]) -> dict[str, Sensed]:
        """A DOF with `learn_lost` off learns no transition with the target unseen at either
        end; what the plant says it applied is what was executed."""
        x, yaw, visible = reading.dofs[X], reading.dofs[YAW], reading.target_visible
        det = Detection(visible, (x.position, yaw.position), (x.velocity, yaw.velocity))
        settings = self.settings
        rewards = (
            reward(x.position, visible, settings.reward),
            reward(yaw.position, visible, settings.reward),
        )
        seen_both = self._seen and visible
        out: dict[str, Sensed] = {}
        for name in dofs:
            dof = DOF[name]
            own = settings.dof(dof)
            out[name] = Sensed(
                state=state(det, dof, settings.state, reading.vehicle_velocity.get(name)),
                reward=min(rewards) if own.joint_reward else rewards[AXIS[dof]],
                executed=reading.applied_setpoints.get(name),
                learn=own.learn_lost or seen_both,
            )
        self.detection, self.reading, self._seen = det, reading, visible
        return out

    def reference(self, dof: str) -> float:
        assert self.detection is not None, "reference before sense"
        d = DOF[dof]
        return pd_setpoint(
            self.detection, d, self._gains[d], self.settings.state, self._limits[d], self._grids[d]
        )

    def guard(self, setpoints: dict[str, float]) -> dict[str, str]:
        return self._wall_guard(setpoints) | self._lost_guard(setpoints)

    def _wall_guard(self, setpoints: dict[str, float]) -> dict[str, str]:
        """Near the tank wall and facing it, no forward surge; why, per DOF it overrode."""
        wall, pose = self.settings.wall, self.reading.pose if self.reading else None
        if not wall.enabled or pose is None or setpoints[X] <= 0.0:
            return {}
        r = math.hypot(pose.x, pose.y)
        facing_out = math.cos(pose.yaw - math.atan2(pose.y, pose.x)) > 0.0
        if r < wall.tank_radius - wall.margin or not facing_out:
            return {}
        setpoints[X] = 0.0
        return {X: "wall guard: stopped surging towards the tank wall"}

    def _lost_guard(self, setpoints: dict[str, float]) -> dict[str, str]:
        """Target lost: no surge and, with `search`, a full-rate turn towards the side it
        was last seen on; why, per DOF it overrode."""
        assert self.detection is not None
        lost, det = self.settings.lost, self.detection
        if not lost.enabled:
            return {}
        if det.visible:
            edge = lost.off_centre
            if edge is None or abs(det.position[AXIS[Dof.YAW]]) < edge or setpoints[X] == 0:
                return {}
            setpoints[X] = 0.0
            return {X: "target off to the side: stopped surging until yaw centres it"}
        why: dict[str, str] = {}
        if setpoints[X] != 0.0:
            setpoints[X] = 0.0
            why[X] = "target lost: stopped surging until it is seen again"
        if lost.search:
            limit = self._limits[Dof.YAW]
            turn = math.copysign(limit, det.position[AXIS[Dof.YAW]])
            if setpoints[YAW] != turn:
                setpoints[YAW] = turn
                why[YAW] = "target lost: turning towards the side it was last seen on"
        return why

    def forget(self) -> None:
        self._seen = False

    def command(
        self, setpoints: dict[str, float], seq: int, stamp: float, ttl: float
    ) -> VelocityCommand:
        return VelocityCommand(
            seq=seq, stamp=stamp, setpoints=setpoints, ttl=ttl, source=self.behavior
        )

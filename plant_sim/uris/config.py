"""Every parameter of the URIS simulator, with where its value comes from.

Sources are marked in each field's description:
  [paper]   Carreras, Ridao & El-Fakdi, IROS 2003 (and the same group's URIS papers): the
            vehicle, the tank and the experiment's sample time and action set.
  [physics] derived from the paper's figures with textbook hydrodynamics (potential-flow
            added mass, sphere drag).
  [assumed] our choice where the paper gives no number; chosen to be plausible for a 30 kg
            vehicle with small thrusters and to make the paper's experiment meaningful.

One `UrisConfig` holds everything; it loads from JSON or TOML (`UrisConfig.from_file`) and
rejects unknown keys so a misspelt parameter fails loudly instead of silently taking a default.
"""

from __future__ import annotations

import json
import math
import tomllib
from enum import StrEnum
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sonqld.behaviours.uris import (
    SURGE_LIMIT,
    YAW_LIMIT,
    Dof,
    RewardConfig,
    StateConfig,
)

__all__ = ["Dof", "RewardConfig", "StateConfig", "UrisConfig"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VehicleConfig(_Strict):
    """Rigid body, added mass and drag of the spherical hull."""

    diameter: float = Field(0.35, gt=0, description="[paper] URIS is a 35 cm sphere (m).")
    mass: float = Field(30.0, gt=0, description="[paper] about 30 kg in air (kg).")
    water_density: float = Field(1000.0, gt=0, description="[assumed] fresh-water tank (kg/m³).")
    added_inertia_yaw: float = Field(
        0.0,
        ge=0,
        description="[physics] a sphere turning about its centre displaces no fluid, so potential"
        " flow gives zero added inertia (kg·m²).",
    )
    linear_drag_surge: float = Field(
        5.0,
        ge=0,
        description="[assumed] skin friction and appendages, dominant below ≈0.2 m/s (N·s/m).",
    )
    drag_coefficient: float = Field(
        0.8,
        gt=0,
        description="[assumed] a sphere's Cd is ≈0.47 at Re ≈ 1e5; thrusters and camera housing"
        " roughly double it. Quadratic drag = ½ ρ Cd A |v| v.",
    )
    linear_drag_yaw: float = Field(
        1.0, ge=0, description="[assumed] rotational drag, mostly the thruster housings (N·m·s)."
    )
    quadratic_drag_yaw: float = Field(
        1.5, ge=0, description="[assumed] quadratic rotational drag (N·m·s²)."
    )

    @property
    def radius(self) -> float:
        return self.diameter / 2.0

    @property
    def added_mass(self) -> float:
        """[physics] potential flow around a sphere: ½ ρ V, the same in every direction."""
        return 0.5 * self.water_density * (4.0 / 3.0) * math.pi * self.radius**3

    @property
    def total_mass(self) -> float:
        return self.mass + self.added_mass

    @property
    def total_inertia_yaw(self) -> float:
        """Solid sphere 2/5 m r² [assumed: mass spread like a uniform sphere] plus added inertia."""
        return 0.4 * self.mass * self.radius**2 + self.added_inertia_yaw

    @property
    def quadratic_drag_surge(self) -> float:
        """½ ρ Cd A with A the hull's frontal area (N·s²/m²)."""
        return 0.5 * self.water_density * self.drag_coefficient * math.pi * self.radius**2


class ThrusterConfig(_Strict):
    """The two horizontal thrusters that give surge and yaw (the other two act in heave)."""

    max_thrust: float = Field(
        5.0,
        gt=0,
        description="[assumed] per thruster, both directions (N); with the drag above it gives"
        " ≈0.45 m/s top speed and ≈0.87 rad/s top yaw rate.",
    )
    lever_arm: float = Field(
        0.2,
        gt=0,
        description="[assumed] lateral distance of each thruster from the centre (m): the hull"
        " radius plus the housing.",
    )
    time_constant: float = Field(
        0.1, gt=0, description="[assumed] first-order thrust response of a small DC thruster (s)."
    )


class ControllerConfig(_Strict):
    """Low-level PI velocity controller: per-DOF velocity set-point → force/torque demand."""

    kp_surge: float = Field(150.0, ge=0, description="[assumed] tuned here, N per m/s of error.")
    ki_surge: float = Field(20.0, ge=0, description="[assumed] tuned here, N per m of error.")
    kp_yaw: float = Field(4.0, ge=0, description="[assumed] tuned here, N·m per rad/s of error.")
    ki_yaw: float = Field(12.0, ge=0, description="[assumed] tuned here, N·m per rad of error.")
    surge_limit: float = Field(
        SURGE_LIMIT, gt=0, description="[assumed] set-points are clipped to ± this (m/s)."
    )
    yaw_limit: float = Field(
        YAW_LIMIT, gt=0, description="[assumed] set-points are clipped to ± this (rad/s)."
    )


class TankConfig(_Strict):
    """The circular test tank; the model is planar, so its 1.2 m depth plays no part."""

    diameter: float = Field(4.5, gt=0, description="[paper] about 4.5 m across (m).")

    @property
    def radius(self) -> float:
        return self.diameter / 2.0


class CameraConfig(_Strict):
    """Forward-looking camera and the vision system that detects the target in its image."""

    horizontal_fov: float = Field(
        math.radians(60.0),
        gt=0,
        lt=math.pi,
        description="[assumed] horizontal field of view of a 2003 analogue camera (rad).",
    )
    forward_offset: float = Field(
        0.175, ge=0, description="[assumed] the camera looks out at the front of the hull (m)."
    )
    desired_distance: float = Field(
        1.0, gt=0, description="[assumed] following distance the X DOF should hold (m)."
    )
    distance_scale: float = Field(
        0.8,
        gt=0,
        description="[assumed] X image position = (distance - desired)/scale, clipped to [-1, 1].",
    )
    max_range: float = Field(
        3.0, gt=0, description="[assumed] beyond this the target is too small to detect (m)."
    )
    min_range: float = Field(
        0.05, gt=0, description="[assumed] nearer than this along the optical axis it is lost (m)."
    )
    position_noise_x: float = Field(
        0.01,
        ge=0,
        description="[assumed] std of the X image position measurement (≈8 mm at 1 m).",
    )
    position_noise_yaw: float = Field(
        0.01,
        ge=0,
        description="[assumed] std of the yaw image position measurement (≈2 px of 320).",
    )
    latency_samples: int = Field(
        0, ge=0, description="[assumed] whole samples between a frame and its report."
    )


class TargetMotion(StrEnum):
    STATIC = "static"
    SINUSOIDAL = "sinusoidal"
    WAYPOINTS = "waypoints"


class TargetConfig(_Strict):
    """The artificial target; it is virtual (no collision) and always stays in the tank."""

    motion: TargetMotion = Field(
        TargetMotion.WAYPOINTS,
        description="[assumed] random waypoints exercise both DOFs in every direction.",
    )
    speed: float = Field(
        0.15,
        ge=0,
        description="[assumed] waypoint speed, or peak speed of the sinusoid (m/s): about"
        " half the vehicle's surge range: a policy must use its range to keep up.",
    )
    centre: tuple[float, float] = Field(
        (0.0, 0.0), description="[assumed] static position, or centre of the sinusoid (m)."
    )
    amplitude: float = Field(0.8, ge=0, description="[assumed] sinusoid amplitude (m).")
    direction: float = Field(
        math.pi / 2, description="[assumed] sinusoid axis, angle from the tank x axis (rad)."
    )
    margin: float = Field(
        0.5, ge=0, description="[assumed] the target stays this far inside the tank wall (m)."
    )
    pause: float = Field(2.0, ge=0, description="[assumed] rest at each waypoint (s).")


class StartConfig(_Strict):
    """Where an episode starts: near the target, looking roughly at it, at a random bearing."""

    distance: tuple[float, float] = Field(
        (0.6, 1.6),
        description="[assumed] camera-to-target distance, uniform in this range (m): X starts"
        " anywhere from -0.5 to +0.75.",
    )
    heading_error: float = Field(
        0.3, ge=0, description="[assumed] heading off the target, uniform in ± this (rad)."
    )

    @model_validator(mode="after")
    def _ordered(self) -> StartConfig:
        if not 0 < self.distance[0] <= self.distance[1]:
            raise ValueError(f"start.distance must be 0 < low <= high, got {self.distance}")
        return self


class UrisConfig(_Strict):
    """The whole simulator: vehicle, actuation, tank, camera, target, reward and timing."""

    sample_time: float = Field(0.3, gt=0, description="[paper] SONQL's control period (s).")
    substep: float = Field(
        0.01, gt=0, description="[assumed] integration step inside a sample (s)."
    )
    vehicle: VehicleConfig = VehicleConfig()
    thrusters: ThrusterConfig = ThrusterConfig()
    controller: ControllerConfig = ControllerConfig()
    tank: TankConfig = TankConfig()
    camera: CameraConfig = CameraConfig()
    target: TargetConfig = TargetConfig()
    start: StartConfig = StartConfig()
    state: StateConfig = StateConfig()
    reward: RewardConfig = RewardConfig()

    @model_validator(mode="after")
    def _consistent(self) -> UrisConfig:
        ratio = self.sample_time / self.substep
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"sample_time ({self.sample_time}) must be a whole number of substeps "
                f"({self.substep})"
            )
        room = self.tank.radius - self.target.margin
        if room <= 0:
            raise ValueError("target.margin leaves no room in the tank")
        if math.hypot(*self.target.centre) > room:
            raise ValueError(f"target.centre lies outside the {room:.2f} m the target may use")
        if (
            self.target.motion is TargetMotion.SINUSOIDAL
            and math.hypot(*self.target.centre) + self.target.amplitude > room
        ):
            raise ValueError("the sinusoid leaves the tank: reduce target.amplitude or centre")
        if self.vehicle.radius >= self.tank.radius:
            raise ValueError("the vehicle does not fit in the tank")
        return self

    def setpoint_limit(self, dof: Dof) -> float:
        """The set-point range ± of one DOF: surge m/s or yaw rad/s."""
        ctl = self.controller
        return ctl.surge_limit if dof is Dof.X else ctl.yaw_limit

    def action_grid(self, dof: Dof, n: int = 21) -> NDArray[np.float64]:
        """The paper's discrete actions: `n` set-points evenly over the DOF's range."""
        limit = self.setpoint_limit(dof)
        return np.linspace(-limit, limit, n)

    @property
    def substeps(self) -> int:
        """Integration steps per sample."""
        return round(self.sample_time / self.substep)

    @classmethod
    def from_file(cls, path: str | Path) -> UrisConfig:
        """Load a `.json` or `.toml` file holding any subset of the fields."""
        p = Path(path)
        text = p.read_text()
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
        return cls.model_validate(data)

"""The whole URIS plant: vehicle, target, camera and command time-to-live on one clock.

Time advances in whole integration substeps; every `sample_time` the camera takes a frame and
an `Observation` is produced. A command holds until its time-to-live runs out (in simulated
time); after that the low-level controller is off and the thrusters are commanded to zero.
Deterministic: the same seed and the same commands at the same substeps give the same
observations, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_sim.uris.camera import Camera
from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.dynamics import VehicleState, step, wrap_angle
from plant_sim.uris.target import Target
from sonqld.behaviours.uris import Detection, reward, state


@dataclass(frozen=True, slots=True)
class Observation:
    """What the plant reports at one sample: sensing, the applied set-points, and the truth."""

    sample: int
    time: float
    detection: Detection
    surge: float
    yaw_rate: float
    applied: tuple[float, float]
    """Set-points in force (surge m/s, yaw rad/s) after clipping; (0, 0) when none is."""
    active: bool
    """Whether a command was in force; False after its time-to-live (thrusters off)."""
    vehicle: VehicleState
    target: tuple[float, float]

    def reward(self, dof: Dof, cfg: UrisConfig) -> float:
        return reward(self.detection.position[dof.axis], self.detection.visible, cfg.reward)

    def state(self, dof: Dof, cfg: UrisConfig) -> tuple[float, float]:
        return state(self.detection, dof, cfg.state)


class UrisSim:
    """Plant state and clock; `step` for lock-step use, `command` + `advance` for real time."""

    def __init__(self, cfg: UrisConfig | None = None) -> None:
        self.cfg = cfg or UrisConfig()
        self._target = Target(self.cfg)
        self._camera = Camera(self.cfg)
        self._vehicle = VehicleState()
        self._count = 0
        self._setpoint = (0.0, 0.0)
        self._expiry = -math.inf
        self._last = self._observe()

    @property
    def time(self) -> float:
        """Simulated seconds since reset."""
        return self._count * self.cfg.substep

    @property
    def substep_count(self) -> int:
        return self._count

    @property
    def next_sample_substep(self) -> int:
        """Substep count at which the next observation is taken."""
        n = self.cfg.substeps
        return (self._count // n + 1) * n

    @property
    def last(self) -> Observation:
        """The latest observation."""
        return self._last

    @property
    def active(self) -> bool:
        return self.time < self._expiry

    def reset(self, seed: int | None = None) -> Observation:
        """New episode: target path, start pose and camera noise all drawn from `seed`."""
        start_rng, target_rng, camera_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
        )
        self._target.reset(target_rng)
        self._camera.reset(camera_rng)
        self._vehicle = self._start_pose(start_rng)
        self._count = 0
        self._setpoint = (0.0, 0.0)
        self._expiry = -math.inf
        self._last = self._observe()
        return self._last

    def command(self, setpoint: tuple[float, float], ttl: float) -> tuple[float, float]:
        """Apply a (surge, yaw rate) set-point from now for `ttl` simulated seconds.

        Returns the set-point actually applied: clipped to the controller's limits.
        """
        ctl = self.cfg.controller
        self._setpoint = (
            max(-ctl.surge_limit, min(ctl.surge_limit, setpoint[0])),
            max(-ctl.yaw_limit, min(ctl.yaw_limit, setpoint[1])),
        )
        self._expiry = self.time + ttl
        return self._setpoint

    def advance(self, substeps: int) -> list[Observation]:
        """Integrate `substeps` steps; returns one observation per sample boundary crossed."""
        out: list[Observation] = []
        dt = self.cfg.substep
        for _ in range(substeps):
            sp = self._setpoint if self.active else None
            self._vehicle = step(self._vehicle, sp, self.cfg, dt)
            self._target.step(dt)
            self._count += 1
            if self._count % self.cfg.substeps == 0:
                self._last = self._observe()
                out.append(self._last)
        return out

    def step(self, setpoint: tuple[float, float] | None, ttl: float = math.inf) -> Observation:
        """Lock-step: command `setpoint` (None: keep the current one) and run to the next sample."""
        if setpoint is not None:
            self.command(setpoint, ttl)
        return self.advance(self.next_sample_substep - self._count)[-1]

    def _observe(self) -> Observation:
        v = self._vehicle
        active = self.active
        return Observation(
            sample=self._count // self.cfg.substeps,
            time=self.time,
            detection=self._camera.observe(v, self._target.position),
            surge=v.surge,
            yaw_rate=v.yaw_rate,
            applied=self._setpoint if active else (0.0, 0.0),
            active=active,
            vehicle=v,
            target=self._target.position,
        )

    def _start_pose(self, rng: np.random.Generator) -> VehicleState:
        """The vehicle at a random bearing from the target, inside the tank, facing it."""
        st, cam = self.cfg.start, self.cfg.camera
        room = self.cfg.tank.radius - self.cfg.vehicle.radius
        tx, ty = self._target.position
        d = float(rng.uniform(*st.distance)) + cam.forward_offset
        error = float(rng.uniform(-st.heading_error, st.heading_error))
        for _ in range(64):
            b = float(rng.uniform(0.0, 2.0 * math.pi))
            x, y = tx + d * math.cos(b), ty + d * math.sin(b)
            if math.hypot(x, y) <= room:
                break
        else:  # no bearing fits: start on the line from the target through the tank centre
            b = math.atan2(-ty, -tx) if (tx, ty) != (0.0, 0.0) else 0.0
            d = min(d, room + math.hypot(tx, ty))
            x, y = tx + d * math.cos(b), ty + d * math.sin(b)
        return VehicleState(x=x, y=y, heading=wrap_angle(b + math.pi + error))

"""URIS in the horizontal plane: rigid body + added mass, drag, two thrusters, PI, tank walls.

Frame: the tank frame of the wire contract (docs/wire.md): origin at the tank centre, x and y
horizontal, z up, heading ψ counter-clockwise from x, so a positive yaw rate turns the vehicle
to its left. Body frame: x forward, y left. The hull is a sphere, so mass, added mass and
translational drag are the same in every direction: the translational motion is integrated as
one world-frame velocity vector (no Coriolis terms needed) and surge/sway are its body-frame
components. Sway is not actuated; it appears only when a wall deflects the vehicle.

`step` is pure: state in, state out, no randomness and no I/O, so the same inputs always give
the same trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_sim.uris.config import UrisConfig


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Everything that evolves: pose, world-frame velocity, thrusts and PI integrators."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0
    thrust_left: float = 0.0
    thrust_right: float = 0.0
    integral_surge: float = 0.0
    integral_yaw: float = 0.0

    @property
    def surge(self) -> float:
        """Body-frame forward velocity (m/s)."""
        return self.vx * math.cos(self.heading) + self.vy * math.sin(self.heading)

    @property
    def sway(self) -> float:
        """Body-frame leftward velocity (m/s)."""
        return -self.vx * math.sin(self.heading) + self.vy * math.cos(self.heading)


def wrap_angle(a: float) -> float:
    """Angle in [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def allocate(
    force: float, torque: float, lever_arm: float, max_thrust: float = math.inf
) -> tuple[float, float]:
    """Surge force and yaw torque → (left, right) thrust; the right one pushing turns left.

    Within `max_thrust` per thruster, yaw first: the differential thrust the torque needs is
    clipped to the thrusters' authority, and the surge force gets what is left on each. Clipping
    each thruster on its own instead lets a saturated surge demand (any surge step over
    ≈ 0.07 m/s with the default PI) take all of both thrusters, leaving yaw no torque for as
    long as the surge takes (≈ 1.5 s): the two velocity-controlled DOFs would not be
    independent (docs/results-uris.md, "Fidelity").
    """
    half_diff = _clamp(torque / (2.0 * lever_arm), max_thrust)
    common = _clamp(force / 2.0, max_thrust - abs(half_diff))
    return common - half_diff, common + half_diff


def step(
    s: VehicleState, setpoint: tuple[float, float] | None, cfg: UrisConfig, dt: float
) -> VehicleState:
    """Advance one integration step of `dt` seconds.

    `setpoint` is (surge m/s, yaw rate rad/s) for the PI controller, or None when there is no
    valid command: then the thrusters are commanded to zero and the integrators cleared, so
    a vehicle without a controller coasts to rest instead of driving on.
    """
    veh, thr, ctl = cfg.vehicle, cfg.thrusters, cfg.controller
    integral_surge, integral_yaw = s.integral_surge, s.integral_yaw
    if setpoint is None:
        cmd_left = cmd_right = integral_surge = integral_yaw = 0.0
    else:
        err_u = setpoint[0] - s.surge
        err_r = setpoint[1] - s.yaw_rate
        # Integrators clamped to the actuators' authority: bounded windup during saturation.
        force_max = 2.0 * thr.max_thrust
        torque_max = force_max * thr.lever_arm
        integral_surge = _clamp(integral_surge + ctl.ki_surge * err_u * dt, force_max)
        integral_yaw = _clamp(integral_yaw + ctl.ki_yaw * err_r * dt, torque_max)
        left, right = allocate(
            ctl.kp_surge * err_u + integral_surge,
            ctl.kp_yaw * err_r + integral_yaw,
            thr.lever_arm,
            thr.max_thrust,
        )
        cmd_left, cmd_right = _clamp(left, thr.max_thrust), _clamp(right, thr.max_thrust)

    # First-order thruster response, exact for a command held over dt.
    k = 1.0 - math.exp(-dt / thr.time_constant)
    t_left = s.thrust_left + k * (cmd_left - s.thrust_left)
    t_right = s.thrust_right + k * (cmd_right - s.thrust_right)
    force = t_left + t_right
    torque = (t_right - t_left) * thr.lever_arm

    # Translation (semi-implicit Euler): isotropic linear + quadratic drag.
    ch, sh = math.cos(s.heading), math.sin(s.heading)
    speed = math.hypot(s.vx, s.vy)
    drag = veh.linear_drag_surge + veh.quadratic_drag_surge * speed
    m = veh.total_mass
    vx = s.vx + dt * (force * ch - drag * s.vx) / m
    vy = s.vy + dt * (force * sh - drag * s.vy) / m
    x = s.x + dt * vx
    y = s.y + dt * vy

    # Rotation.
    yaw_drag = (veh.linear_drag_yaw + veh.quadratic_drag_yaw * abs(s.yaw_rate)) * s.yaw_rate
    yaw_rate = s.yaw_rate + dt * (torque - yaw_drag) / veh.total_inertia_yaw
    heading = wrap_angle(s.heading + dt * yaw_rate)

    # Tank wall: put the hull back on the wall and remove the velocity into it.
    r_max = cfg.tank.radius - veh.radius
    r = math.hypot(x, y)
    if r > r_max:
        nx, ny = x / r, y / r
        x, y = nx * r_max, ny * r_max
        into = vx * nx + vy * ny
        if into > 0.0:
            vx -= into * nx
            vy -= into * ny

    return VehicleState(
        x=x,
        y=y,
        heading=heading,
        vx=vx,
        vy=vy,
        yaw_rate=yaw_rate,
        thrust_left=t_left,
        thrust_right=t_right,
        integral_surge=integral_surge,
        integral_yaw=integral_yaw,
    )


def terminal_surge(cfg: UrisConfig) -> float:
    """Analytic top speed: both thrusters at full thrust against linear + quadratic drag."""
    d1, d2 = cfg.vehicle.linear_drag_surge, cfg.vehicle.quadratic_drag_surge
    f = 2.0 * cfg.thrusters.max_thrust
    return (-d1 + math.sqrt(d1 * d1 + 4.0 * d2 * f)) / (2.0 * d2)


def terminal_yaw_rate(cfg: UrisConfig) -> float:
    """Analytic top yaw rate: full differential thrust against rotational drag."""
    d1, d2 = cfg.vehicle.linear_drag_yaw, cfg.vehicle.quadratic_drag_yaw
    n = 2.0 * cfg.thrusters.max_thrust * cfg.thrusters.lever_arm
    if d2 == 0.0:
        return n / d1
    return (-d1 + math.sqrt(d1 * d1 + 4.0 * d2 * n)) / (2.0 * d2)


def _clamp(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))

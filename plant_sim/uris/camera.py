"""Forward-looking pinhole camera and the vision system that finds the target in its image.

Per DOF the vision system reports a normalised image position in [-1, 1]:
  X:   (distance - desired) / distance_scale, clipped: 0 at the following distance, +1 too far.
  yaw: horizontal image coordinate, tan(bearing) / tan(fov/2): 0 straight ahead, +1 at the
       left edge of the field of view (a positive, counter-clockwise yaw rate turns towards
       it).
On both DOFs a positive set-point reduces a positive error.
Velocities are what a tracker would estimate: the finite difference of consecutive noisy
positions over the sample time, in normalised units per second (sonqld.behaviours.uris scales
them into the learnt state). Reports lag the frames by `latency_samples`.

A lost target (behind the camera, outside the field of view, beyond `max_range`) reads as
being at the edge it was last seen on (position ±1, velocity 0): its reward is the lost
reward anyway, and a state of "at the edge" keeps the learnt state space free of a value
that would mean both "centred" and "lost".
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from plant_sim.uris.config import CameraConfig, UrisConfig
from plant_sim.uris.dynamics import VehicleState
from sonqld.behaviours.uris import Detection


@dataclass(frozen=True, slots=True)
class Projection:
    """The noiseless geometry of one frame."""

    visible: bool
    position: tuple[float, float]


def project(s: VehicleState, target: tuple[float, float], cam: CameraConfig) -> Projection:
    """Where the target falls in the image of a vehicle in state `s` (no noise, no delay)."""
    ch, sh = math.cos(s.heading), math.sin(s.heading)
    dx = target[0] - (s.x + cam.forward_offset * ch)
    dy = target[1] - (s.y + cam.forward_offset * sh)
    ahead = dx * ch + dy * sh
    left = -dx * sh + dy * ch
    distance = math.hypot(ahead, left)
    bearing = math.atan2(left, ahead)
    half_fov = cam.horizontal_fov / 2.0
    visible = ahead >= cam.min_range and abs(bearing) <= half_fov and distance <= cam.max_range
    # Behind the image plane the pinhole formula flips sign: report the edge on its side.
    yaw_pos = _clip1(left / ahead / math.tan(half_fov)) if ahead > 0.0 else math.copysign(1.0, left)
    x_pos = _clip1((distance - cam.desired_distance) / cam.distance_scale)
    return Projection(visible, (x_pos, yaw_pos))


class Camera:
    """Noisy, delayed, finite-difference vision reports, one per sample."""

    def __init__(self, cfg: UrisConfig) -> None:
        self._cam = cfg.camera
        self._sample_time = cfg.sample_time
        self._rng = np.random.default_rng(0)
        # The frame reported now and the one before it, `latency_samples` behind the newest.
        self._depth = cfg.camera.latency_samples + 2
        self._frames: deque[tuple[bool, tuple[float, float]]] = deque(maxlen=self._depth)
        self._last_seen = (0.0, 0.0)

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._frames.clear()
        self._last_seen = (0.0, 0.0)

    def observe(self, s: VehicleState, target: tuple[float, float]) -> Detection:
        """Take one frame now and return the report due now (latency frames old)."""
        cam = self._cam
        p = project(s, target, cam)
        noise_x, noise_yaw = self._rng.normal(0.0, 1.0, 2)
        measured = (
            _clip1(p.position[0] + cam.position_noise_x * float(noise_x)),
            _clip1(p.position[1] + cam.position_noise_yaw * float(noise_yaw)),
        )
        frame = (p.visible, measured)
        if not self._frames:
            self._frames.extend([frame] * self._depth)
        else:
            self._frames.append(frame)
        (prev_visible, prev), (visible, pos) = self._frames[0], self._frames[1]
        if not visible:
            edge = (math.copysign(1.0, self._last_seen[0]), math.copysign(1.0, self._last_seen[1]))
            return Detection(False, edge, (0.0, 0.0))
        self._last_seen = pos
        if not prev_visible:
            return Detection(True, pos, (0.0, 0.0))
        t = self._sample_time
        return Detection(True, pos, ((pos[0] - prev[0]) / t, (pos[1] - prev[1]) / t))


def _clip1(x: float) -> float:
    return max(-1.0, min(1.0, x))

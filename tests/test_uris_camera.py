"""Camera geometry and the vision system's reports: centre, FOV edges, behind, range, latency."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.uris.camera import Camera, project
from plant_sim.uris.config import CameraConfig, UrisConfig
from plant_sim.uris.dynamics import VehicleState

CAM = CameraConfig()
FRONT = CAM.forward_offset  # the camera sits at the front of the hull


def at(distance: float, bearing: float, heading: float = 0.7) -> tuple[float, float]:
    """A target `distance` from the camera of a vehicle at the origin, `bearing` off its axis."""
    cx, cy = FRONT * math.cos(heading), FRONT * math.sin(heading)
    a = heading + bearing
    return cx + distance * math.cos(a), cy + distance * math.sin(a)


VEHICLE = VehicleState(heading=0.7)


def test_straight_ahead_at_the_desired_distance_is_centred() -> None:
    p = project(VEHICLE, at(CAM.desired_distance, 0.0), CAM)
    assert p.visible
    assert p.position == pytest.approx((0.0, 0.0), abs=1e-12)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_edge_of_the_field_of_view_is_plus_minus_one(side: float) -> None:
    p = project(VEHICLE, at(1.0, side * (CAM.horizontal_fov / 2 - 1e-9)), CAM)
    assert p.visible
    assert p.position[1] == pytest.approx(side, abs=1e-6)  # left of centre is positive


def test_outside_the_field_of_view_is_not_visible() -> None:
    p = project(VEHICLE, at(1.0, CAM.horizontal_fov / 2 + 0.01), CAM)
    assert not p.visible
    assert p.position[1] == 1.0


def test_behind_the_camera_is_not_visible() -> None:
    p = project(VEHICLE, at(1.0, math.pi - 0.2), CAM)
    assert not p.visible
    assert p.position[1] == 1.0  # behind on the left: the left edge, not a flipped image


def test_too_far_is_not_visible() -> None:
    assert project(VEHICLE, at(CAM.max_range - 0.01, 0.1), CAM).visible
    assert not project(VEHICLE, at(CAM.max_range + 0.01, 0.1), CAM).visible


def test_x_position_is_scaled_distance_error_clipped() -> None:
    for d in (0.5, 1.0, 1.4, 2.5):
        p = project(VEHICLE, at(d, 0.2), CAM)
        expected = max(-1.0, min(1.0, (d - CAM.desired_distance) / CAM.distance_scale))
        assert p.position[0] == pytest.approx(expected)


def noiseless(latency: int = 0) -> UrisConfig:
    return UrisConfig.model_validate(
        {"camera": {"position_noise_x": 0.0, "position_noise_yaw": 0.0, "latency_samples": latency}}
    )


@pytest.mark.parametrize("latency", [0, 1, 3])
def test_reports_lag_by_latency_and_velocity_is_a_finite_difference(latency: int) -> None:
    cfg = noiseless(latency)
    cam = Camera(cfg)
    cam.reset(np.random.default_rng(0))
    bearings = [0.02 * k for k in range(10)]
    truth = [project(VEHICLE, at(1.2, b), cfg.camera).position for b in bearings]
    reports = [cam.observe(VEHICLE, at(1.2, b)) for b in bearings]
    for k in range(latency + 1, len(bearings)):
        seen = truth[k - latency]
        assert reports[k].position == pytest.approx(seen)
        prev = truth[k - latency - 1]
        rate = ((seen[0] - prev[0]) / 0.3, (seen[1] - prev[1]) / 0.3)
        assert reports[k].velocity == pytest.approx(rate)
    assert reports[0].velocity == (0.0, 0.0)  # no previous frame yet


def test_lost_target_reads_at_the_edge_it_left_by() -> None:
    cfg = noiseless()
    cam = Camera(cfg)
    cam.reset(np.random.default_rng(0))
    cam.observe(VEHICLE, at(1.5, -0.4))  # seen right of centre and too far
    lost = cam.observe(VEHICLE, at(1.5, -1.5))
    assert not lost.visible
    assert lost.position == (1.0, -1.0)
    assert lost.velocity == (0.0, 0.0)
    back = cam.observe(VEHICLE, at(1.5, -0.3))
    assert back.visible and back.velocity == (0.0, 0.0)  # no rate across a gap


def test_noise_has_the_configured_spread() -> None:
    cfg = UrisConfig()
    cam = Camera(cfg)
    cam.reset(np.random.default_rng(3))
    target = at(1.1, 0.1)
    p = np.array([cam.observe(VEHICLE, target).position for _ in range(4000)])
    true = project(VEHICLE, target, cfg.camera).position
    assert p.mean(axis=0) == pytest.approx(true, abs=1e-3)
    assert p.std(axis=0) == pytest.approx(
        (cfg.camera.position_noise_x, cfg.camera.position_noise_yaw), rel=0.05
    )


def test_ego_velocity_replaces_what_the_camera_cannot_measure() -> None:
    from plant_sim.uris.config import Dof, StateConfig
    from sonqld.behaviours.uris import Detection, state

    lost = Detection(visible=False, position=(1.0, -1.0), velocity=(0.0, 0.0))
    seen = Detection(visible=True, position=(0.1, 0.2), velocity=(0.3, -0.4))
    ego = StateConfig(blind_velocity="ego")
    # The default reports what the camera says; "ego" only changes blind states.
    assert state(lost, Dof.YAW, StateConfig(), 0.2) == (-1.0, 0.0)
    assert state(seen, Dof.YAW, ego, 0.2) == state(seen, Dof.YAW, StateConfig(), 0.2)
    p, v = state(lost, Dof.YAW, ego, 0.2)
    assert p == -1.0
    assert v == pytest.approx(-ego.ego_gain_yaw * 0.2 / ego.velocity_scale_yaw)
    # Turning the other way is another state: the learner can tell towards from away.
    assert state(lost, Dof.YAW, ego, -0.2)[1] == pytest.approx(-v)
    clipped = Detection(visible=True, position=(1.0, 0.0), velocity=(0.05, 0.0))
    assert state(clipped, Dof.X, ego, 0.1)[1] == pytest.approx(
        -ego.ego_gain_x * 0.1 / ego.velocity_scale_x
    )

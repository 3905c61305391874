"""The fidelity figures of docs/results-uris.md: the velocity loops against the sample time and
what one action does to the next learnt state (plant_sim.uris.fidelity)."""

from __future__ import annotations

from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.fidelity import coupling, one_sample_effect, settle


def test_yaw_loop_settles_within_a_sample_surge_does_not() -> None:
    cfg = UrisConfig()
    assert settle(Dof.YAW, 0.0, 0.5, cfg)["t90_s"] < cfg.sample_time
    assert settle(Dof.YAW, 0.5, -0.5, cfg)["t90_s"] < cfg.sample_time
    full = settle(Dof.X, 0.0, 0.3, cfg)
    assert 4 * cfg.sample_time < full["t90_s"] < 6 * cfg.sample_time  # thrust-limited
    assert full["done_after_one_sample"] < 0.25
    assert settle(Dof.X, 0.0, 0.03, cfg)["t90_s"] < 2 * cfg.sample_time  # one action step


def test_one_action_barely_moves_the_next_x_state() -> None:
    cfg = UrisConfig()
    x, yaw = one_sample_effect(Dof.X, cfg), one_sample_effect(Dof.YAW, cfg)
    # x: the whole action range moves the next velocity state by less than its noise, and
    # far less than the vehicle's own (unobserved) surge does.
    assert x["action_span"] < x["finite_difference_noise_std"]
    assert x["hidden_velocity_span"] > 10 * x["action_span"]
    # yaw: one action step alone is about the noise; the range is twenty times it.
    assert yaw["action_span"] > 20 * yaw["finite_difference_noise_std"]


def test_a_full_surge_step_leaves_yaw_its_torque() -> None:
    cfg = UrisConfig()
    alone = settle(Dof.YAW, 0.0, 0.5, cfg)["t90_s"]
    both = coupling(cfg)  # +0.3 m/s and +0.5 rad/s at once
    assert both["yaw_t90_s"] <= alone + 0.02  # yaw first in the allocation
    assert both["yaw_rate_after_one_sample"] > 0.45

"""The assembled plant: determinism, command time-to-live, clipping, target, reward, config."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from plant_sim.uris.config import RewardConfig, TargetMotion, UrisConfig
from plant_sim.uris.sim import UrisSim
from plant_sim.uris.target import Target
from sonqld.behaviours.uris import reward


def commands(n: int, seed: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(seed)
    return [(float(u), float(r)) for u, r in rng.uniform(-0.4, 0.4, (n, 2))]


def test_same_seed_and_commands_give_identical_readings() -> None:
    cmds = commands(60, 1)
    runs = []
    for _ in range(2):
        sim = UrisSim()
        runs.append([sim.reset(42), *(sim.step(c) for c in cmds)])
    assert runs[0] == runs[1]
    other = UrisSim()
    assert [other.reset(43), *(other.step(c) for c in cmds)] != runs[0]


def test_substep_advance_equals_lock_step() -> None:
    """`command` + `advance` (how real time drives it) is the same plant as `step`."""
    a, b = UrisSim(), UrisSim()
    a.reset(5)
    b.reset(5)
    for c in commands(20, 2):
        a.command(c, ttl=math.inf)
        (obs,) = a.advance(a.cfg.substeps)
        assert obs == b.step(c)


def test_setpoints_are_clipped_to_the_controller_limits() -> None:
    sim = UrisSim()
    sim.reset(0)
    assert sim.command((2.0, -3.0), ttl=1.0) == (0.3, -0.5)
    assert sim.step(None).applied == (0.3, -0.5)


def test_command_times_out_and_thrusters_go_to_zero() -> None:
    sim = UrisSim()
    sim.reset(0)
    sim.command((0.3, 0.4), ttl=0.9)
    obs = sim.step(None)
    for _ in range(2):
        assert obs.active and obs.applied == (0.3, 0.4)
        obs = sim.step(None)
    assert obs.time == pytest.approx(0.9)
    assert not obs.active and obs.applied == (0.0, 0.0)
    for _ in range(4):
        obs = sim.step(None)
    v = obs.vehicle
    assert abs(v.thrust_left) < 1e-4 and abs(v.thrust_right) < 1e-4


def test_a_newer_command_replaces_the_old_one_and_its_ttl() -> None:
    sim = UrisSim()
    sim.reset(0)
    sim.command((0.1, 0.0), ttl=0.3)
    sim.advance(20)
    sim.command((0.2, 0.1), ttl=0.3)
    obs = sim.advance(sim.next_sample_substep - sim.substep_count)[-1]
    assert obs.active and obs.applied == (0.2, 0.1)


@pytest.mark.parametrize("motion", list(TargetMotion))
def test_target_stays_in_the_tank(motion: TargetMotion) -> None:
    cfg = UrisConfig.model_validate({"target": {"motion": motion.value, "speed": 0.3}})
    room = cfg.tank.radius - cfg.target.margin
    for seed in range(5):
        t = Target(cfg)
        t.reset(np.random.default_rng(seed))
        path = []
        for _ in range(20_000):
            t.step(0.01)
            path.append(t.position)
        r = np.hypot(*np.array(path).T)
        assert r.max() <= room + 1e-9
        moved = np.hypot(*np.diff(np.array(path), axis=0).T).sum()
        if motion is TargetMotion.STATIC:
            assert moved == 0.0
        else:  # 200 s at up to 0.3 m/s (pauses at waypoints, slower sinusoid flanks)
            assert 20.0 < moved <= 60.0 + 1e-6


def test_target_speed_is_configured_speed() -> None:
    cfg = UrisConfig.model_validate({"target": {"speed": 0.12, "pause": 0.0}})
    t = Target(cfg)
    t.reset(np.random.default_rng(0))
    p0 = t.position
    t.step(0.5)
    assert math.dist(p0, t.position) == pytest.approx(0.06)


def test_reward_regions() -> None:
    cfg = RewardConfig(good=0.2, bad=0.6)
    assert [reward(p, True, cfg) for p in (0.0, -0.2, 0.21, -0.59, 0.6, -1.0)] == [
        1.0,
        1.0,
        0.0,
        0.0,
        -1.0,
        -1.0,
    ]
    assert reward(0.0, False, cfg) == -1.0
    with pytest.raises(ValidationError):
        RewardConfig(good=0.6, bad=0.2)


def test_config_files_and_their_errors(tmp_path: Path) -> None:
    toml = tmp_path / "u.toml"
    toml.write_text('sample_time = 0.3\n[target]\nmotion = "sinusoidal"\nspeed = 0.1\n')
    cfg = UrisConfig.from_file(toml)
    assert cfg.target.motion is TargetMotion.SINUSOIDAL and cfg.target.speed == 0.1
    js = tmp_path / "u.json"
    js.write_text(json.dumps({"camera": {"latency_samples": 2}}))
    assert UrisConfig.from_file(js).camera.latency_samples == 2
    with pytest.raises(ValidationError, match="extra"):
        UrisConfig.model_validate({"camera": {"fov": 1.0}})  # misspelt: not silently ignored
    with pytest.raises(ValidationError, match="leaves the tank"):
        UrisConfig.model_validate({"target": {"motion": "sinusoidal", "amplitude": 2.0}})
    with pytest.raises(ValidationError, match="whole number of substeps"):
        UrisConfig(substep=0.007)

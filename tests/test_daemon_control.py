"""The daemon's pure tick logic: states, rewards, samples, actions, override, stale, weights."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from learning_defaults import dof_config

from plant_sim.uris.config import Dof
from schemas import DofMeasurement, Pose2D, SensorReading, Weights
from sonqld.appconfig import AppConfig
from sonqld.control import Controller, WeightsRejected, check_weights


def config(**daemon: object) -> AppConfig:
    return AppConfig(
        dofs={Dof.YAW: dof_config(), Dof.X: dof_config()},
        daemon={"seed": 1, **daemon},
    )


def controller(cfg: AppConfig) -> Controller:
    return Controller(cfg, cfg.behaviour())


def reading(
    seq: int,
    yaw: float = 0.0,
    x: float = 0.0,
    *,
    visible: bool = True,
    applied: tuple[float, float] = (0.0, 0.0),
    pose: Pose2D | None = None,
) -> SensorReading:
    return SensorReading(
        seq=seq,
        stamp=0.3 * seq,
        target_visible=visible,
        dofs={
            "x": DofMeasurement(position=x, velocity=0.2),
            "yaw": DofMeasurement(position=yaw, velocity=-0.4),
        },
        vehicle_velocity={"x": 0.0, "yaw": 0.0},
        applied_setpoints={"x": applied[0], "yaw": applied[1]},
        pose=pose,
    )


def weights_favouring(cfg: AppConfig, dof: Dof, sign: float, version: int = 1) -> Weights:
    """A network whose Q grows with `sign` × action: greedy picks an end of the range."""
    sizes = cfg.sonql(cfg.behaviour(), dof).layer_sizes  # (3, 6, 1)
    w1 = np.zeros((sizes[1], sizes[0]), np.float32)
    w1[0, 2] = sign
    w2 = np.zeros((1, sizes[1]), np.float32)
    w2[0, 0] = 1.0
    return Weights.from_arrays(
        [(w1, np.zeros(sizes[1], np.float32)), (w2, np.zeros(1, np.float32))],
        version=version,
        stamp=0.0,
        samples_seen=1,
        db_size=1,
    )


def install(ctl: Controller, dof: Dof, w: Weights) -> bool:
    return ctl.install_weights(dof, check_weights(w, ctl.learnt[dof].config), w.version, w.stamp)


def greedy_to_the_top(dof: Dof, **tables: object) -> Controller:
    """Both DOFs learnt (`tables` over the config), `dof` greedy on weights that pick its
    largest action."""
    cfg = AppConfig(dofs={Dof.YAW: dof_config(), Dof.X: dof_config()}, daemon={"seed": 1}, **tables)
    ctl = controller(cfg)
    assert install(ctl, dof, weights_favouring(cfg, dof, 1.0))
    ctl.set_epsilon(dof, 0.0)
    return ctl


def test_first_reading_gives_no_sample_then_transitions_carry_the_executed_action() -> None:
    ctl = controller(config())
    assert ctl.sense(reading(0, yaw=0.1)) == {}
    ctl.act(0.0)
    samples = ctl.sense(reading(1, yaw=0.7, applied=(0.0, 0.25)))
    s = samples[Dof.YAW]
    assert s.seq == 0 and s.stamp == pytest.approx(0.3)
    assert s.state == [0.1, -0.4]  # yaw velocity -0.4 /s over a 1.0 /s scale
    assert s.next_state == [0.7, -0.4]
    assert s.reward == -1.0
    assert s.action == 0.25  # what the plant reports it ran, whatever was proposed
    assert samples[Dof.X].state == [0.0, pytest.approx(0.4)]  # 0.2 /s over a 0.5 /s scale
    ctl.act(0.0)
    assert ctl.sense(reading(2))[Dof.YAW].seq == 1


@pytest.mark.parametrize(
    ("position", "visible", "expected"),
    [(0.1, True, 1.0), (-0.2, True, 1.0), (0.4, True, 0.0), (-0.6, True, -1.0), (0.0, False, -1.0)],
)
def test_reward_regions(position: float, visible: bool, expected: float) -> None:
    ctl = controller(config())
    ctl.sense(reading(0))
    ctl.act(0.0)
    assert ctl.sense(reading(1, yaw=position, visible=visible))[Dof.YAW].reward == expected


def test_without_weights_it_explores_and_says_so() -> None:
    ctl = controller(config())
    actions = set()
    for seq in range(30):
        ctl.sense(reading(seq))
        d = ctl.act(0.0)
        actions.add(d.command.setpoints["yaw"])
        assert d.telemetry[Dof.YAW].mode == "no_weights"
        assert d.telemetry[Dof.YAW].weights_version == 0
    grid = np.linspace(-0.5, 0.5, 21)
    assert len(actions) > 5
    assert all(np.isclose(grid, a).any() for a in actions)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_greedy_action_follows_the_weights(sign: float) -> None:
    cfg = config()
    ctl = controller(cfg)
    assert install(ctl, Dof.YAW, weights_favouring(cfg, Dof.YAW, sign))
    ctl.set_epsilon(Dof.YAW, 0.0)
    ctl.sense(reading(0))
    d = ctl.act(0.0)
    assert d.command.setpoints["yaw"] == pytest.approx(0.5 * sign)
    assert d.telemetry[Dof.YAW].mode == "greedy"
    assert d.telemetry[Dof.YAW].proposed_action == d.telemetry[Dof.YAW].executed_action


def test_weights_validation_shape_and_version() -> None:
    cfg = config()
    ctl = controller(cfg)
    wrong = Weights.from_arrays(
        [
            (np.zeros((4, 3), np.float32), np.zeros(4, np.float32)),
            (np.zeros((1, 4), np.float32), np.zeros(1, np.float32)),
        ],
        version=5,
        stamp=0.0,
        samples_seen=0,
        db_size=0,
    )
    with pytest.raises(WeightsRejected) as err:
        check_weights(wrong, ctl.learnt[Dof.YAW].config)
    assert err.value.reason == "shape"
    assert install(ctl, Dof.YAW, weights_favouring(cfg, Dof.YAW, 1.0, version=3))
    assert not install(ctl, Dof.YAW, weights_favouring(cfg, Dof.YAW, -1.0, version=3))
    assert ctl.rejections["weights/yaw:old_version"] == 1
    assert ctl.learnt[Dof.YAW].version == 3


def test_wall_guard_overrides_forward_surge_and_the_sample_keeps_what_ran() -> None:
    ctl = greedy_to_the_top(Dof.X)
    near_wall_facing_out = Pose2D(x=2.0, y=0.0, yaw=0.1)
    ctl.sense(reading(0, pose=near_wall_facing_out))
    d = ctl.act(0.0)
    t = d.telemetry[Dof.X]
    assert t.mode == "override" and t.proposed_action == pytest.approx(0.3)
    assert d.command.setpoints["x"] == 0.0 == t.executed_action
    assert ctl.sense(reading(1, applied=(0.0, 0.0)))[Dof.X].action == 0.0
    facing_in = Pose2D(x=2.0, y=0.0, yaw=3.0)
    ctl.act(0.0)
    ctl.sense(reading(2, pose=facing_in))
    assert ctl.act(0.0).command.setpoints["x"] == pytest.approx(0.3)


@pytest.mark.parametrize("enabled", [True, False])
def test_a_lost_target_stops_the_learnt_surge_unless_the_guard_is_off(enabled: bool) -> None:
    ctl = greedy_to_the_top(Dof.X, task={"lost": {"enabled": enabled}})
    ctl.sense(reading(0, x=-1.0, visible=False))
    d = ctl.act(0.0)
    t = d.telemetry[Dof.X]
    assert t.proposed_action == pytest.approx(0.3)
    if enabled:
        assert t.mode == "override" and "target lost" in t.reason
        assert d.command.setpoints["x"] == 0.0 == t.executed_action
    else:
        assert t.mode == "greedy" and d.command.setpoints["x"] == pytest.approx(0.3)
    ctl.sense(reading(1, x=0.5))  # seen again: the learnt surge is back
    assert ctl.act(0.0).command.setpoints["x"] == pytest.approx(0.3)


@pytest.mark.parametrize("search", [True, False])
def test_with_search_a_lost_target_turns_the_learnt_yaw_to_its_last_side(search: bool) -> None:
    ctl = greedy_to_the_top(Dof.YAW, task={"lost": {"search": search}})  # greedy: full left
    near_wall_facing_out = Pose2D(x=2.0, y=0.0, yaw=0.1)
    ctl.sense(reading(0, yaw=-1.0, visible=False, pose=near_wall_facing_out))  # lost right
    d = ctl.act(0.0)
    t = d.telemetry[Dof.YAW]
    assert t.proposed_action == pytest.approx(0.5)
    if search:
        assert t.mode == "override" and "last seen" in t.reason
        assert d.command.setpoints["yaw"] == -0.5 == t.executed_action
    else:
        assert t.mode == "greedy" and d.command.setpoints["yaw"] == pytest.approx(0.5)
    assert d.command.setpoints["x"] == 0.0  # the surge stops either way
    ctl.sense(reading(1, yaw=0.3))  # seen again: the learnt turn is back
    assert ctl.act(0.0).command.setpoints["yaw"] == pytest.approx(0.5)


@pytest.mark.parametrize("hold", [1, 3])
def test_random_actions_are_held_for_explore_hold_ticks_and_stay_a_share_epsilon(
    hold: int,
) -> None:
    cfg = AppConfig(
        dofs={Dof.YAW: dof_config(explore_hold=hold), Dof.X: dof_config("reference")},
        daemon={"seed": 1},
    )
    ctl = controller(cfg)
    assert install(ctl, Dof.YAW, weights_favouring(cfg, Dof.YAW, 1.0))  # greedy: +0.5
    proposed = []
    for seq in range(6000):
        ctl.sense(reading(seq))
        proposed.append(ctl.act(0.0).telemetry[Dof.YAW].proposed_action)
    values = np.array(proposed)
    random = ~np.isclose(values, 0.5)
    # A share ε of all actions is random (less the 1 in 21 random picks of the greedy one).
    assert random.mean() == pytest.approx(0.3 * 20 / 21, abs=0.03)
    runs, start = [], None  # maximal runs of one random value
    for i in range(1, len(values)):
        if start is None and random[i]:
            start = i
        elif start is not None and values[i] != values[start]:
            runs.append(i - start)
            start = i if random[i] else None
    assert len(runs) > 300
    if hold > 1:
        assert all(n % hold == 0 for n in runs), runs[:20]


def test_stale_sensor_stops_and_breaks_the_transition() -> None:
    ctl = controller(config())
    ctl.sense(reading(0))
    ctl.act(0.0)
    d = ctl.stale(0.9, 0.0, "no reading")
    assert d.command.setpoints == {"x": 0.0, "yaw": 0.0}
    assert d.telemetry[Dof.YAW].mode == "stale_sensor"
    assert ctl.sense(reading(5)) == {}  # no sample across the gap
    ctl.act(0.0)
    assert Dof.YAW in ctl.sense(reading(6))


def test_repeated_and_incomplete_readings_are_not_accepted() -> None:
    ctl = controller(config())
    assert ctl.accept(reading(3))
    ctl.sense(reading(3))
    assert not ctl.accept(reading(3))
    broken = reading(4).model_copy(update={"dofs": {"x": DofMeasurement(position=0, velocity=0)}})
    assert not ctl.accept(broken)
    assert ctl.rejections["sensors:missing_dof"] == 1


def test_average_reward_over_the_last_20() -> None:
    ctl = controller(config())
    ctl.sense(reading(0))
    ctl.act(0.0)
    for seq in range(1, 31):
        ctl.sense(reading(seq, yaw=0.0 if seq <= 10 else 0.9))
        d = ctl.act(0.0)
    assert d.telemetry[Dof.YAW].avg_reward_20 == -1.0


def test_lock_step_waits_for_weights_covering_the_sample() -> None:
    cfg = config()
    ctl = controller(cfg)
    both = (Dof.X, Dof.YAW)
    assert not ctl.weights_cover(0.3, both)
    w = weights_favouring(cfg, Dof.YAW, 1.0).model_copy(update={"stamp": 0.3})
    install(ctl, Dof.YAW, w)
    install(ctl, Dof.X, weights_favouring(cfg, Dof.X, 1.0).model_copy(update={"stamp": 0.6}))
    assert ctl.weights_cover(0.3, both) and not ctl.weights_cover(0.6, both)
    # A DOF that sent no sample this tick (learn_lost off, target unseen) is not waited for.
    assert ctl.weights_cover(0.6, [Dof.X]) and ctl.weights_cover(0.9, [])


def test_without_learn_lost_transitions_touching_an_unseen_target_are_not_sampled() -> None:
    cfg = AppConfig(
        dofs={Dof.YAW: dof_config(), Dof.X: dof_config()},
        task={"dofs": {"x": {"learn_lost": False}}},
        daemon={"seed": 1},
    )
    ctl = controller(cfg)
    seen = [True, True, False, False, True, True]
    sampled: dict[Dof, list[int]] = {Dof.X: [], Dof.YAW: []}
    for seq, visible in enumerate(seen):
        for dof, s in ctl.sense(reading(seq, visible=visible)).items():
            sampled[dof].append(s.seq)
            assert s.stamp == pytest.approx(0.3 * seq)
        d = ctl.act(0.0)
    # Transitions 0→1 and 4→5 are seen at both ends; yaw (the default) learns all five.
    assert sampled[Dof.X] == [0, 1] and ctl.learnt[Dof.X].seq == 2
    assert sampled[Dof.YAW] == [0, 1, 2, 3, 4]
    # The unlearnt transitions' rewards (lost: -1) still count in the average.
    assert d.telemetry[Dof.X].avg_reward_20 == pytest.approx((1 - 1 - 1 + 1 + 1) / 5)


def test_the_control_loop_and_the_dashboard_never_import_torch() -> None:
    """torch and numba cost ≈ 0.2 GB and seconds of start-up: only the learner loads them."""
    modules = "sonqld.cli, sonqld.daemon, sonqld.dashboard.cli, plant_sim.uris.node"
    probe = (
        f"import sys, {modules}; sonqld.cli.build_parser(); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'numba')))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_rehearsal_changes_nothing_the_tick_uses() -> None:
    """`Controller.rehearse` warms the tick's code (`Daemon.rehearse`): the decisions, the
    samples and the random draws after it are those without it."""
    runs = []
    for rehearse in (False, True):
        cfg = config()
        ctl = controller(cfg)
        assert install(ctl, Dof.YAW, weights_favouring(cfg, Dof.YAW, 1.0))
        decisions = []
        for seq in range(30):
            r = reading(seq, yaw=0.3 * np.sin(seq), x=0.1 * np.cos(seq))
            if rehearse:
                ctl.rehearse(r)
            assert ctl.accept(r)
            samples = ctl.sense(r)
            if rehearse:
                ctl.rehearse(r)
            decision = ctl.act(0.0)
            decisions.append((decision.command.model_dump(), samples, ctl.rejection_counts()))
        runs.append(decisions)
    assert runs[0] == runs[1]

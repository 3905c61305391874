"""The learning loop's compiled shortcuts give what the plain numpy forms give, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plant_sim import mountain_car as mc
from sonqld.core.config import SONQLConfig
from sonqld.core.database import SampleDatabase
from sonqld.core.network import q_values
from sonqld.core.sonql import SONQL, _scaled_sample, _surely_within, _td_summary
from sonqld.core.torch_network import unaugment
from sonqld_bench.evaluation import car_steps

CONFIG = SONQLConfig(
    state_low=(-1.2, -0.07, 3.0),
    state_high=(0.6, 0.07, 11.5),
    action_low=-2.0,
    action_high=3.0,
    n_actions=5,
    hidden=(6,),
    gamma=0.93,
    density=0.3,
    value_scale=0.37,
    mirror=True,
)


def test_observe_scales_as_the_config_does() -> None:
    rng = np.random.default_rng(1)
    agent = SONQL(CONFIG, n_nets=8)
    for _ in range(200):
        state, next_state = rng.uniform(-20.0, 20.0, (2, 8, 3)) * rng.choice([1e-3, 1.0, 1e3])
        action, reward = rng.uniform(-3.0, 3.0, (2, 8))
        steps = rng.integers(1, 40, 8)
        got = _scaled_sample(state, action, reward, next_state, steps, agent._scaling)
        want = (
            CONFIG.scale_state(state).astype(np.float32),
            CONFIG.scale_action(action).astype(np.float32),
            CONFIG.scale_state(next_state).astype(np.float32),
            np.asarray(reward * CONFIG.value_scale, np.float32),
            CONFIG.scale_reward(reward / CONFIG.return_weight(steps)).astype(np.float32),
        )
        for g, w in zip(got, want, strict=True):
            assert g.tobytes() == w.tobytes()


def test_the_update_arrays_follow_every_insert_as_a_rebuild_gives_them() -> None:
    rng = np.random.default_rng(2)
    agent = SONQL(CONFIG, n_nets=3)
    capacity = agent.db.capacity
    for i in range(1500):
        agent.observe(
            rng.uniform(CONFIG.state_low, CONFIG.state_high, (3, 3)),
            rng.uniform(-2.0, 3.0, 3),
            rng.uniform(-1.0, 1.0, 3),
            rng.uniform(CONFIG.state_low, CONFIG.state_high, (3, 3)),
            rng.random(3) < 0.1,
            steps=rng.integers(1, 6, 3),
        )
        if i % 7 == 0:
            agent._database_arrays()  # kept current from here on, slot by slot
    assert agent.db.capacity > capacity  # it grew on the way
    kept = agent._database_arrays()
    agent._arrays_key = None
    rebuilt = agent._database_arrays()
    valid = rebuilt["valid"]
    for name in ("inputs", "next_inputs", "reward", "discount"):
        assert kept[name][valid].tobytes() == rebuilt[name][valid].tobytes(), name


def test_the_loss_summary_is_the_numpy_formula() -> None:
    rng = np.random.default_rng(3)
    td = rng.normal(0.0, 3.0, (4, 300)).astype(np.float32)
    valid = rng.random((4, 300)) < 0.7
    valid[2] = False
    sizes, mean_squared = _td_summary(td, valid)
    np.testing.assert_array_equal(sizes, valid.sum(axis=1))
    want = np.where(valid, td.astype(np.float64) ** 2, 0.0).sum(axis=1) / np.maximum(sizes, 1)
    np.testing.assert_allclose(mean_squared, want, rtol=1e-13)
    assert mean_squared[2] == 0.0


def test_an_insert_refuses_rows_of_the_wrong_shape() -> None:
    db = SampleDatabase(2, 2, 0.1)
    row, rows = np.zeros(2, np.float32), np.zeros((2, 2), np.float32)
    with pytest.raises(ValueError, match="next_state must be"):
        db.insert(rows, row, row, row, rows[:1], np.zeros(2, bool))
    with pytest.raises(ValueError, match="steps must be"):
        db.insert(rows, row, row, row, rows, np.zeros(2, bool), steps=np.ones(3, np.int64))
    assert db.sizes().tolist() == [0, 0]


def test_replaced_weights_are_the_ones_read_and_averaged() -> None:
    agent = SONQL(CONFIG.model_copy(update={"averaging": 0.9, "mirror": False}), n_nets=2)
    agent.observe(np.zeros((2, 3)) + 5.0, np.zeros(2), np.ones(2), np.zeros((2, 3)) + 5.0,
                  np.zeros(2, bool))  # fmt: skip
    agent.learn()
    agent.weights = [w.clone() * 2.0 for w in agent.weights]  # as a restore replaces them
    agent.average = [a.clone() for a in agent.average]
    for got, want in zip(agent.online_layers(), unaugment(agent.weights), strict=True):
        assert all(g.tobytes() == w.tobytes() for g, w in zip(got, want, strict=True))
    before = [a.clone() for a in agent.average]
    agent.learn()
    for average, old, w in zip(agent.average, before, agent.weights, strict=True):
        torch.testing.assert_close(average, old.lerp(w, 0.1), rtol=0.0, atol=0.0)


def test_acting_values_are_those_of_the_online_layers_as_they_change() -> None:
    rng = np.random.default_rng(4)
    agent = SONQL(CONFIG.model_copy(update={"mirror": False}), n_nets=4)
    for i in range(60):
        state = rng.uniform(CONFIG.state_low, CONFIG.state_high, (4, 3))
        scaled = CONFIG.scale_state(state)
        want = q_values(agent.online_layers(), scaled, CONFIG.scale_action(CONFIG.actions()))
        assert agent.q_values(scaled).tobytes() == want.tobytes()
        agent.observe(state, rng.uniform(-2.0, 3.0, 4), rng.uniform(-1, 1, 4), state,
                      np.zeros(4, bool))  # fmt: skip
        agent.learn()
        if i == 30:  # as a restore replaces them: the next values are the new weights'
            agent.weights = [w.clone() * 1.5 for w in agent.weights]


def test_the_bound_is_skipped_only_where_the_float32_check_passes_too() -> None:
    """`_bound_output` skips its numpy check where `_surely_within` says so: then that check
    must find every network inside; near the bound, or on a NaN, it must run."""
    rng = np.random.default_rng(5)
    bound = np.float32(10.0)
    verdicts = {}
    for scale in (1e-3, 0.5, 1.0, 1.2, 3.0):
        out = (rng.uniform(-1.0, 1.0, (200, 16, 1)) * scale).astype(np.float32)
        verdicts[scale] = _surely_within(out, float(bound))
        if verdicts[scale]:
            assert (np.abs(out).sum(axis=(1, 2)) <= bound).all()
        out[3, 0, 0] = np.nan
        assert not _surely_within(out, float(bound))
    assert verdicts == {1e-3: True, 0.5: True, 1.0: False, 1.2: False, 3.0: False}
    assert not _surely_within(np.full((2, 16, 1), np.float32(10 / 16)), 10.0)  # no room left


def test_the_compiled_car_step_is_step_batch() -> None:
    rng = np.random.default_rng(4)
    n = 20_000
    p = rng.uniform(mc.MIN_POSITION, mc.MAX_POSITION, n)
    v = rng.uniform(-mc.MAX_SPEED, mc.MAX_SPEED, n)
    p[:50], v[:50] = mc.MIN_POSITION, -mc.MAX_SPEED  # the wall
    force = rng.choice(np.asarray(mc.ACTIONS), n)
    next_state, goal = car_steps(np.stack([p, v], axis=1), force)
    p_next, v_next, reached = mc.step_batch(p, v, force)
    assert next_state[:, 0].tobytes() == p_next.tobytes()
    assert next_state[:, 1].tobytes() == v_next.tobytes()
    np.testing.assert_array_equal(goal, reached)


def test_an_insert_grows_the_database_only_when_a_row_is_still_full() -> None:
    db = SampleDatabase(1, 2, 0.1, capacity=4)
    for x in (-0.9, -0.3, 0.3, 0.9):
        row = np.array([[x, x]], np.float32)
        db.insert(row, row[:, 0], row[:, 0], row[:, 0], row, np.zeros(1, bool))
    assert db.used == db.capacity == 4
    near = np.array([[-0.9, -0.9]], np.float32)  # evicts the first sample: its slot is free
    db.insert(near, near[:, 0], near[:, 0], near[:, 0], near, np.zeros(1, bool))
    assert db.capacity == 4 and db.slots.tolist() == [0]
    far = np.array([[0.0, -0.9]], np.float32)  # evicts nothing: the row is full, so it grows
    db.insert(far, far[:, 0], far[:, 0], far[:, 0], far, np.zeros(1, bool))
    assert db.capacity == 8 and db.slots.tolist() == [4] and db.used == 5


def test_a_database_whose_arrays_disagree_is_refused_not_overrun() -> None:
    with pytest.raises(ValueError, match="at least one sample"):
        SampleDatabase(1, 2, 0.1, capacity=0)
    db = SampleDatabase(2, 2, 0.1, capacity=8)
    rows, row = np.zeros((2, 2), np.float32), np.zeros(2, np.float32)
    db.insert(rows, row, row, row, rows, np.zeros(2, bool))
    db.state = db.state[:, :2].copy()  # as a restore from a bad payload would leave it
    with pytest.raises(ValueError, match="the database's state is"):
        db.insert(rows + 0.5, row, row, row, rows, np.zeros(2, bool))


def test_the_batch_step_refuses_more_samples_than_its_arrays_hold() -> None:
    from sonqld.core import batch_kernel

    agent = SONQL(CONFIG.model_copy(update={"mirror": False}), n_nets=2)
    agent.observe(np.zeros((2, 3)) + 5.0, np.zeros(2), np.ones(2), np.zeros((2, 3)) + 5.0,
                  np.zeros(2, bool))  # fmt: skip
    a, c = agent._database_arrays(), agent.config
    args = (a["inputs"], a["next_inputs"], a["reward"], a["discount"], a["valid"])
    bounds = (c.target_range, c.learning_rate, c.error_bound)
    for n_samples in (agent.db.capacity + 1, -1):
        with pytest.raises(ValueError, match="samples of a capacity of"):
            batch_kernel.batch_step(
                agent._numpy_views()[0], *args, n_samples, agent.scaled_actions_np, *bounds
            )
    doubles = tuple(w.astype(np.float64) for w in agent._numpy_views()[0])
    with pytest.raises(ValueError, match="layer 0: the compiled step needs a writeable"):
        batch_kernel.batch_step(doubles, *args, 1, agent.scaled_actions_np, *bounds)


def test_observe_refuses_a_sample_of_no_transitions() -> None:
    agent = SONQL(CONFIG, n_nets=1)
    one = np.zeros((1, 3)) + 5.0
    with pytest.raises(ValueError, match="at least one transition"):
        agent.observe(one, np.zeros(1), np.ones(1), one, np.zeros(1, bool), steps=np.zeros(1, int))
    assert agent.db.sizes().tolist() == [0]


def test_a_replaced_config_scales_the_next_samples() -> None:
    agent = SONQL(CONFIG.model_copy(update={"mirror": False}), n_nets=1)
    agent.config = agent.config.model_copy(update={"value_scale": 2.0})
    one = np.zeros((1, 3)) + 5.0
    agent.observe(one, np.zeros(1), np.full(1, 0.5), one, np.zeros(1, bool))
    assert agent.db.reward[0, 0] == np.float32(1.0)


def test_warm_compiles_what_a_sample_goes_through() -> None:
    from sonqld.core import batch_kernel, sonql

    for depth in (1, 2):
        sonql.warm(depth)
    assert {kind[0] for kind in batch_kernel._compiled} >= {2, 3}  # the step, by layer count
    assert _scaled_sample.signatures and _td_summary.signatures

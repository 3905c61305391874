"""The tick path's shortcuts give what the plain forms give, bit for bit."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from schemas import encode
from schemas.examples import examples
from sonqld.behaviours.uris import nearest
from sonqld.core.config import RANGE_MARGIN, SONQLConfig, inside, widened, within
from sonqld.core.network import ActionInputs, init_layers, network_inputs, q_values
from sonqld.core.policy import epsilon_greedy_one


def plain_forward(layers, x):  # the batched form every network once took
    h = x
    for i, (w, b) in enumerate(layers):
        h = h @ np.swapaxes(w, -1, -2) + b[..., None, :]
        if i < len(layers) - 1:
            h = np.tanh(h)
    return h[..., 0]


@pytest.mark.parametrize("sizes", [(3, 6, 1), (3, 15, 15, 1), (5, 12, 1)])
def test_one_network_forward_is_the_batched_formula(sizes: tuple[int, ...]) -> None:
    rng = np.random.default_rng(7)
    actions = np.linspace(-1.0, 1.0, 21)
    for _ in range(200):
        layers = [(w[0] * rng.uniform(0.1, 8.0), b[0]) for w, b in init_layers(sizes, rng)]
        s = rng.uniform(-1.0, 1.0, sizes[0] - 1)
        want = plain_forward(layers, network_inputs(s, actions))
        assert q_values(layers, s, actions).tobytes() == want.tobytes()


@pytest.mark.parametrize("sizes", [(3, 6, 1), (3, 15, 15, 1), (5, 12, 1)])
def test_the_tick_s_action_inputs_give_q_values_bit_for_bit(sizes: tuple[int, ...]) -> None:
    rng = np.random.default_rng(9)
    actions = np.linspace(-1.0, 1.0, 21)
    inputs = ActionInputs(actions, sizes[0] - 1)
    for _ in range(200):
        layers = [(w[0] * rng.uniform(0.1, 8.0), b[0]) for w, b in init_layers(sizes, rng)]
        s = rng.uniform(-1.2, 1.2, sizes[0] - 1)
        got = inputs.q_values(layers, s.tolist())
        assert got.tobytes() == q_values(layers, s, actions).tobytes()
    with pytest.raises(ValueError, match="a state of"):
        inputs.q_values(layers, [0.0] * sizes[0])


def test_one_state_scales_as_the_array_form() -> None:
    config = SONQLConfig(
        state_low=(-1.2, -0.07, 3.0), state_high=(0.6, 0.07, 11.5), action_low=-1.0,
        action_high=1.0, n_actions=3,
    )  # fmt: skip
    rng = np.random.default_rng(10)
    for _ in range(1000):
        state = rng.uniform(-20.0, 20.0, 3) * rng.choice([1e-3, 1.0, 1e3])
        got = np.array(config.scale_one_state(state.tolist()))
        assert got.tobytes() == config.scale_state(state).tobytes()
        single = state.astype(np.float32)  # a behaviour's numpy values: float64 first, as there
        got = np.array(config.scale_one_state(list(single)))
        assert got.tobytes() == config.scale_state(single).tobytes()


def test_widened_bounds_accept_what_the_range_check_always_accepted() -> None:
    def old_within(values, lows, highs):  # type: ignore[no-untyped-def]  # before widened()
        return all(
            lo - RANGE_MARGIN * (hi - lo) <= x <= hi + RANGE_MARGIN * (hi - lo)
            for x, lo, hi in zip(values, lows, highs, strict=False)
        )

    rng = np.random.default_rng(11)
    lows, highs = (-1.2, -0.07, 0.0), (0.6, 0.07, 1e-9)
    bounds = widened(lows, highs)
    for _ in range(2000):
        values = [
            rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo))
            for lo, hi in zip(lows, highs, strict=True)
        ]
        assert (
            inside(values, *bounds)
            == within(values, lows, highs)
            == old_within(values, lows, highs)
        )
    for edge in (bounds[0], bounds[1]):  # the widened bounds themselves are inside
        assert inside(edge, *bounds) and old_within(edge, lows, highs)
    assert not inside([float("nan"), 0.0, 0.0], *bounds)


def test_the_widened_ranges_check_what_the_config_always_checked() -> None:
    config = SONQLConfig(
        state_low=(-1.0, -2.0), state_high=(1.0, 2.0), action_low=-1.0, action_high=1.0,
        n_actions=3,
    )  # fmt: skip
    ranges = config.ranges()
    state_range, reward_range = (config.state_low, config.state_high), ((-1.0,), (1.0,))
    rng = np.random.default_rng(13)
    values = [*rng.uniform(-3.0, 3.0, 200), float("nan"), 1.1, -2.2, 2.2]
    for _ in range(3000):
        state = tuple(rng.choice(values, 2))
        end = None if rng.random() < 0.5 else tuple(rng.choice(values, 2))
        reward = float(rng.choice([*rng.uniform(-1.5, 1.5, 5), float("nan")]))
        want = not (  # `out_of_range` before `Ranges`
            within(state, *state_range)
            and within(end or (), *state_range)
            and within((reward,), *reward_range)
        )
        assert ranges.out_of_range(state, None, reward, end or ()) == want


def test_nearest_action_is_argmin_with_its_ties() -> None:
    rng = np.random.default_rng(12)
    for n in (2, 3, 21, 101):
        grid = np.linspace(-0.5, 0.5, n)
        midpoints = (grid[:-1] + grid[1:]) / 2
        for u in [*rng.uniform(-0.7, 0.7, 500), *grid, *midpoints, -0.5, 0.5]:
            want = float(grid[int(np.argmin(np.abs(grid - u)))])
            assert nearest(grid.tolist(), float(u)) == want


def test_batched_forward_unchanged() -> None:
    rng = np.random.default_rng(8)
    layers = init_layers((3, 6, 1), rng, n_nets=5)
    states = rng.uniform(-1.0, 1.0, (5, 2))
    x = network_inputs(states, np.linspace(-1.0, 1.0, 21))
    assert q_values(layers, states, np.linspace(-1.0, 1.0, 21)).tobytes() == (
        plain_forward(layers, x).tobytes()
    )


def test_encode_is_packb_of_model_dump() -> None:
    for msg in examples():
        body = {"schema": msg.SCHEMA, "schema_version": msg.VERSION, **msg.model_dump()}
        assert encode(msg) == msgpack.packb(body, use_bin_type=True)


def test_epsilon_greedy_one_draws_as_before() -> None:
    q = np.random.default_rng(3).normal(size=21).astype(np.float32)
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(500):
        best = int(np.argmax(q))
        explore = b.random() < 0.3
        rand = int(b.integers(0, q.shape[-1]))
        assert epsilon_greedy_one(q, 0.3, a) == ((rand, True) if explore else (best, False))
    assert a.random() == b.random()

"""The tick path's shortcuts give what the plain forms give, bit for bit."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from schemas import encode
from schemas.examples import examples
from sonqld.core.network import init_layers, network_inputs, q_values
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

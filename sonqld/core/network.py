"""The Q-network: input = scaled state ‖ scaled action, tanh hidden layers, one linear Q output.

Weights are a list of (W, b) layers, W shaped (..., out, in) and b (..., out). A leading batch
axis holds independent networks (one per benchmark trial); the robot uses a single network.
This module is numpy only: the control loop and the dashboard use `q_values` and never import
torch (≈ 0.3 GB and seconds of start-up). Training runs on the torch forms in `torch_network`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Layers = list[tuple[NDArray[np.float32], NDArray[np.float32]]]


def init_layers(sizes: tuple[int, ...], rng: np.random.Generator, n_nets: int = 1) -> Layers:
    """Random initial weights ("direct Q-learning"), uniform in ±1/sqrt(fan_in) as torch does."""
    layers: Layers = []
    for fan_in, fan_out in itertools.pairwise(sizes):
        bound = 1.0 / np.sqrt(fan_in)
        w = rng.uniform(-bound, bound, (n_nets, fan_out, fan_in)).astype(np.float32)
        b = rng.uniform(-bound, bound, (n_nets, fan_out)).astype(np.float32)
        layers.append((w, b))
    return layers


def network_inputs(
    scaled_state: NDArray[np.floating], scaled_actions: NDArray[np.floating]
) -> NDArray[np.float32]:
    """Pair each state (..., S) with every action (A,): returns (..., A, S + 1)."""
    s = np.asarray(scaled_state, dtype=np.float32)
    a = np.asarray(scaled_actions, dtype=np.float32)
    x = np.empty((*s.shape[:-1], a.size, s.shape[-1] + 1), np.float32)
    x[..., :-1] = s[..., None, :]
    x[..., -1] = a
    return x


def forward_numpy(layers: Layers, x: NDArray[np.float32]) -> NDArray[np.float32]:
    """Q for inputs x (..., N, in) → (..., N). Batched layers need x with the same leading axis.

    One network (2-D weights) takes the robot's path: the same matmul, add and tanh on the
    same operands as the batched form, so the same float32 results, with the additions and
    tanh in place (a tick's pass is a few µs of numpy calls, not of arithmetic).
    """
    last = len(layers) - 1
    h = x
    if layers[0][0].ndim == 2:
        for i, (w, b) in enumerate(layers):
            h = np.matmul(h, w.T)
            h += b
            if i < last:
                np.tanh(h, out=h)
        return h[..., 0]
    for i, (w, b) in enumerate(layers):
        h = h @ np.swapaxes(w, -1, -2) + b[..., None, :]
        if i < last:
            h = np.tanh(h)
    return h[..., 0]


def q_values(
    layers: Layers, scaled_state: NDArray[np.floating], scaled_actions: NDArray[np.floating]
) -> NDArray[np.float32]:
    """Q(s, a) for every discretised action: state (..., S) → (..., A).

    For batched layers (T, out, in) the state's first axis is the network axis.
    """
    x = network_inputs(scaled_state, scaled_actions)
    if layers[0][0].ndim == 3:
        flat = x.reshape(x.shape[0], -1, x.shape[-1])
        return forward_numpy(layers, flat).reshape(x.shape[:-1])
    return forward_numpy(layers, x)


class ActionInputs:
    """`network_inputs` of one state at a time for a fixed action set, in one buffer whose
    action column is written once: `q_values` for a single network, the same float32 results,
    without a tick's allocations and copies."""

    def __init__(self, scaled_actions: NDArray[np.floating], state_dim: int) -> None:
        self._x = np.empty((np.size(scaled_actions), state_dim + 1), np.float32)
        self._x[:, -1] = scaled_actions
        self._state_dim = state_dim

    def q_values(self, layers: Layers, scaled_state: Sequence[float]) -> NDArray[np.float32]:
        """Q(s, a) for every action (A,) of one network (2-D weights)."""
        if len(scaled_state) != self._state_dim:
            raise ValueError(f"a state of {self._state_dim} values, got {len(scaled_state)}")
        x = self._x
        for i, value in enumerate(scaled_state):
            x[:, i] = value  # rounded to float32 as `network_inputs`' cast rounds it
        return forward_numpy(layers, x)


def select(layers: Layers, index: int) -> Layers:
    """One network out of a batch, with its batch axis dropped (the shape the robot uses)."""
    return [(w[index], b[index]) for w, b in layers]

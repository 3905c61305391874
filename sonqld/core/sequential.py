"""The paper's sequential update: one back-propagation step per stored sample, compiled.

A sweep visits each learner's samples in its own random order and takes one gradient step of
α on ½ (Q(s, a) − y)² per sample, the target y = r + γᵏ · maxₐ' Q(s', a') (k the steps the
sample folds; less the action gap's term, if any) computed with the weights as they are at
that moment. Each step touches a few hundred numbers, so in torch the per-call overhead (≈25
calls a step) would dominate by two orders of magnitude; this is the same arithmetic as
`SONQL._step` on one sample, written as scalar loops for numba, in place on the augmented
weights (see `torch_network.augment`).

The weights and the work buffers are passed as tuples of arrays (homogeneous tuples compile to
plain pointers; a numba typed List costs a helper call and reference counting per access, and
building one from Python ≈ 0.3 ms a call). One learner (the robot) runs `sequential_sweep`
serially: a thread pool for one task only adds wake-up latency (≈ 25 ms a sweep measured on a
loaded 2-core machine); `sequential_sweep_parallel` spreads many learners over threads.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
from numpy.typing import NDArray

F32 = NDArray[np.float32]


@njit(cache=True)
def _forward_from(weights, t, h, first, activations):  # type: ignore[no-untyped-def]
    """Layers `first`.. from h (the input of layer `first`) into `activations[layer][t]`; Q."""
    n_layers = len(weights)
    for layer in range(first, n_layers):
        w = weights[layer]
        out = activations[layer][t]
        for o in range(w.shape[2]):
            z = np.float32(0.0)
            for i in range(w.shape[1]):
                z += h[i] * w[t, i, o]
            out[o] = np.tanh(z) if layer < n_layers - 1 else z
        h = out
    return activations[n_layers - 1][t, 0]


@njit(cache=True)
def _forward(weights, t, x, activations):  # type: ignore[no-untyped-def]
    """Fill `activations[layer][t]` layer by layer from input x; return Q (the linear output)."""
    return _forward_from(weights, t, x, 0, activations)


@njit(cache=True)
def _best(weights, t, state, n_state, scaled_actions, activations, base):  # type: ignore[no-untyped-def]
    """maxₐ Q(s, a) over the discretised actions, s = state[:n_state].

    The first layer's state and bias part is computed once; each action only adds its column.
    """
    w0 = weights[0]
    for o in range(w0.shape[2]):
        z = np.float32(0.0)
        for i in range(n_state):
            z += state[i] * w0[t, i, o]
        base[o] = z + w0[t, n_state + 1, o]
    best = -np.inf
    for k in range(scaled_actions.size):
        a = scaled_actions[k]
        h = activations[0][t]
        for o in range(w0.shape[2]):
            h[o] = np.tanh(base[o] + a * w0[t, n_state, o])
        best = max(best, _forward_from(weights, t, h, 1, activations))
    return best


@njit(cache=True)
def _sweep_one(  # type: ignore[no-untyped-def]
    t,
    weights,
    inputs,
    next_inputs,
    reward,
    discount,
    order,
    sizes,
    scaled_actions,
    alpha,
    gap,
    clip,
    td,
    activations,
    deltas,
    xs,
    bases,
):
    """Learner t's sweep over samples order[t, :sizes[t]] (see `sequential_sweep`)."""
    n_layers = len(weights)
    n_state = next_inputs.shape[2] - 1
    x = xs[t]
    base = bases[t]
    for j in range(sizes[t]):
        n = order[t, j]
        best = _best(weights, t, next_inputs[t, n], n_state, scaled_actions, activations, base)
        target = reward[t, n] + best * discount[t, n]
        x[:] = inputs[t, n]
        best_here = np.float32(0.0)
        if gap > 0.0:
            best_here = _best(weights, t, x, n_state, scaled_actions, activations, base)
        q = _forward(weights, t, x, activations)  # after _best: the step needs its activations
        if gap > 0.0:
            target -= gap * (best_here - q)
        target = min(max(target, clip[0]), clip[1])
        error = q - target
        td[t, n] = error
        deltas[n_layers - 1][t, 0] = min(max(error, -clip[2]), clip[2])
        for layer in range(n_layers - 1, -1, -1):
            w = weights[layer]
            h_in = x if layer == 0 else activations[layer - 1][t]
            delta = deltas[layer][t]
            if layer > 0:
                back = deltas[layer - 1][t]
                for i in range(w.shape[1]):
                    s = np.float32(0.0)
                    for o in range(w.shape[2]):
                        s += w[t, i, o] * delta[o]
                    back[i] = s * (1.0 - h_in[i] * h_in[i])
            for i in range(w.shape[1]):
                for o in range(w.shape[2]):
                    w[t, i, o] -= alpha * h_in[i] * delta[o]


@njit(cache=True)
def _serial(  # type: ignore[no-untyped-def]
    weights, inputs, next_inputs, reward, discount, order, sizes, acts, alpha, gap, clip,
    td, a, d, xs, b,
):  # fmt: skip
    for t in range(inputs.shape[0]):
        _sweep_one(
            t, weights, inputs, next_inputs, reward, discount, order, sizes, acts, alpha, gap, clip,
            td, a, d, xs, b,
        )  # fmt: skip


@njit(parallel=True, cache=True)
def _parallel(  # type: ignore[no-untyped-def]
    weights, inputs, next_inputs, reward, discount, order, sizes, acts, alpha, gap, clip,
    td, a, d, xs, b,
):  # fmt: skip
    for t in prange(inputs.shape[0]):
        _sweep_one(
            t, weights, inputs, next_inputs, reward, discount, order, sizes, acts, alpha, gap, clip,
            td, a, d, xs, b,
        )  # fmt: skip


def sequential_sweep(
    weights: tuple[F32, ...],
    inputs: F32,
    next_inputs: F32,
    reward: F32,
    discount: F32,
    order: NDArray[np.int64],
    sizes: NDArray[np.int64],
    scaled_actions: F32,
    alpha: float,
    td: F32,
    parallel: bool,
    target_range: tuple[float, float],
    error_bound: float,
    action_gap: float,
) -> None:
    """One sequential sweep for every learner t, visiting samples order[t, :sizes[t]].

    weights: the augmented layers (T, in + 1, out), updated in place. inputs (T, N, S + 2) =
    [s, a, 1]; next_inputs (T, N, S + 1) = [s', 1]; discount (T, N) = γ^steps, 0 where
    terminal. Writes each sample's TD error (Q − y,
    before its step) into td (T, N). `parallel` runs the learners on numba's thread pool.
    With `action_gap` β each target is lowered by β (maxₐ Q(s, a) − Q(s, a)) first
    (`SONQLConfig.action_gap`). Each target y is clipped to `target_range` (see
    `SONQLConfig.clip_targets`), each error to ±`error_bound` in the gradient
    (`SONQLConfig.td_clip`).
    """
    n_nets = inputs.shape[0]
    activations = tuple(np.empty((n_nets, w.shape[2]), np.float32) for w in weights)
    deltas = tuple(np.empty((n_nets, w.shape[2]), np.float32) for w in weights)
    xs = np.empty((n_nets, inputs.shape[2]), np.float32)
    bases = np.empty((n_nets, weights[0].shape[2]), np.float32)
    kernel = _parallel if parallel and n_nets > 1 else _serial
    # Units that die (weights decaying towards 0) make products underflow: each one then costs
    # a microcode assist of ~100 cycles, which slowed sweeps 2-5x in long runs. Flush-to-zero
    # for the kernel only (this thread's FP mode, restored after; 0.2 µs).
    flushes = torch.set_flush_denormal(True)
    try:
        kernel(
            weights, inputs, next_inputs, reward, discount, order, sizes, scaled_actions,
            np.float32(alpha), np.float32(action_gap),
            # clip: (lowest target, highest target, largest |error| in the gradient)
            (np.float32(target_range[0]), np.float32(target_range[1]), np.float32(error_bound)),
            td, activations, deltas, xs, bases,
        )  # fmt: skip
    finally:
        if flushes:
            torch.set_flush_denormal(False)

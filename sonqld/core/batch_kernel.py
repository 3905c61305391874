"""The batch SONQL step (`SONQL._step`) fused, in numba: where gcc cannot build `batch_step.c`.

The same algorithm as the C kernel, which it equals to the last bit or two (TD errors within
an ulp, weights after a step within 3e-8; the gradient sums part in 16 lanes, not 8): each
trial's valid samples go through targets, forward pass, TD error and back-propagation in
blocks of BLOCK that stay in L1, unit-major, with the C kernel's rational tanh; the first
layer's sums over s' are shared by the target's actions. Numba compiles with LLVM for the host CPU
(no C compiler); its arithmetic is IEEE's, with multiply-adds fused where the CPU has them
(as gcc's -march=native build). What made LLVM vectorise it (the first version ran 6x slower
than C): `error_model="numpy"` (else every division checks for zero, and tanh stays
scalar); every loop over a block's samples runs 16 times or more with a constant count
(shorter loops that need an overlap check are not vectorised); and the sums of a dense layer
take four inputs a pass, because LLVM cannot tell that the row of sums and the input rows
never overlap, so the row goes through memory once per pass instead of staying in registers.
That last is most of what is left: ≈ 1.25x the C kernel's time (docs/results.md).

Same arithmetic as the torch step: targets r + γ·max_a' Q(s', a') clamped to
[target_low, target_high], TD error Q(s, a) − y on valid samples only, one step of α on
½ Σ td² with every gradient taken at the weights before the step, each error clipped to
±error_bound in the gradient (the Huber loss; infinity for none). Layers are the augmented
matrices of `torch_network.augment` (in + 1 rows, the last one the bias; hidden layers carry
a constant unit), (trials, in, out).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import NDArray

if TYPE_CHECKING:  # the tensors come in as arguments: importing this module needs no torch
    import torch

BLOCK = 64
"""Samples a block: 8 vectors of 8 floats (AVX2), enough independent sums to hide latency."""
LANES = 16
"""Partial sums each gradient element keeps across a trial's blocks: BLOCK / 4, four samples
a pass through memory, and 16 for the vectoriser (above)."""

F = np.float32
TANH_CLAMP = F(7.90531110763549805)
P13, P11, P9 = F(-2.76076847742355e-16), F(2.00018790482477e-13), F(-8.60467152213735e-11)
P7, P5, P3, P1 = (
    F(5.12229709037114e-08),
    F(1.48572235717979e-05),
    F(6.37261928875436e-04),
    F(4.89352455891786e-03),
)
Q6, Q4, Q2, Q0 = (
    F(1.19825839466702e-06),
    F(1.18534705686654e-04),
    F(2.26843463243900e-03),
    F(4.89352518554385e-03),
)


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def rational_tanh(x):  # type: ignore[no-untyped-def]
    """Eigen's rational minimax tanh (degree 13 over 6), within 3e-7: torch's costs 3.4 ns.
    The C kernel's, and the greedy evaluation's (`sonqld_bench.evaluation`)."""
    x = min(max(x, -TANH_CLAMP), TANH_CLAMP)
    x2 = x * x
    p = x2 * P13 + P11
    p = p * x2 + P9
    p = p * x2 + P7
    p = p * x2 + P5
    p = p * x2 + P3
    p = p * x2 + P1
    q = x2 * Q6 + Q4
    q = q * x2 + Q2
    q = q * x2 + Q0
    return x * p / q


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def _accumulate(out, o, inp, n_in, w):  # type: ignore[no-untyped-def]
    """out[o] = Σ_i w[i] · inp[i], summed in the order of i, four inputs a pass: the row of sums
    goes through memory once per four products (LLVM does not know that `out` and `inp` never
    overlap, so it cannot keep it in registers)."""
    for k in range(BLOCK):
        out[o, k] = F(0.0)
    i = 0
    while i + 4 <= n_in:
        w0, w1, w2, w3 = w[i], w[i + 1], w[i + 2], w[i + 3]
        for k in range(BLOCK):
            acc = out[o, k] + w0 * inp[i, k]
            acc += w1 * inp[i + 1, k]
            acc += w2 * inp[i + 2, k]
            out[o, k] = acc + w3 * inp[i + 3, k]
        i += 4
    for j in range(i, n_in):
        wv = w[j]
        for k in range(BLOCK):
            out[o, k] += wv * inp[j, k]


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def _accumulate2(out, o, inp, n_in, wa, wb):  # type: ignore[no-untyped-def]
    """`_accumulate` of rows o (weights wa) and o + 1 (wb) at once: each input row loaded once
    for both (the same sums, bit for bit)."""
    for k in range(BLOCK):
        out[o, k] = F(0.0)
        out[o + 1, k] = F(0.0)
    i = 0
    while i + 4 <= n_in:
        a0, a1, a2, a3 = wa[i], wa[i + 1], wa[i + 2], wa[i + 3]
        b0, b1, b2, b3 = wb[i], wb[i + 1], wb[i + 2], wb[i + 3]
        for k in range(BLOCK):
            x0, x1, x2, x3 = inp[i, k], inp[i + 1, k], inp[i + 2, k], inp[i + 3, k]
            acc = out[o, k] + a0 * x0
            acc += a1 * x1
            acc += a2 * x2
            out[o, k] = acc + a3 * x3
            acc = out[o + 1, k] + b0 * x0
            acc += b1 * x1
            acc += b2 * x2
            out[o + 1, k] = acc + b3 * x3
        i += 4
    for j in range(i, n_in):
        a, b = wa[j], wb[j]
        for k in range(BLOCK):
            out[o, k] += a * inp[j, k]
            out[o + 1, k] += b * inp[j, k]


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def _dense(w, t, n_in, n_out, inp, out, hidden):  # type: ignore[no-untyped-def]
    """out[o] = Σ_i w[t, i, o] · inp[i] for a block; a hidden layer applies tanh and sets its
    last unit, the constant one, to exactly 1."""
    n_computed = n_out - 1 if hidden else n_out
    o = 0
    while o + 2 <= n_computed:
        _accumulate2(out, o, inp, n_in, w[t, :, o], w[t, :, o + 1])
        o += 2
    if o < n_computed:
        _accumulate(out, o, inp, n_in, w[t, :, o])
    if hidden:
        for o in range(n_computed):
            for k in range(BLOCK):
                out[o, k] = rational_tanh(out[o, k])
    if hidden:
        for k in range(BLOCK):
            out[n_out - 1, k] = F(1.0)


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def _forward(weights, t, act, first):  # type: ignore[no-untyped-def]
    """Layers `first`.. of the network: act[l] holds layer l's input; Q ends in act[L][0]."""
    n_layers = len(weights)
    for layer in range(first, n_layers):
        w = weights[layer]
        _dense(w, t, w.shape[1], w.shape[2], act[layer], act[layer + 1], layer < n_layers - 1)


@njit(error_model="numpy")
def _discounted(best, discount):  # type: ignore[no-untyped-def]
    """γ·best rounded before the reward is added (no fused multiply-add), as torch does."""
    return best * discount


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _batch_step(  # type: ignore[no-untyped-def]
    weights,
    inputs,
    next_inputs,
    reward,
    discount,
    valid,
    n_samples,
    scaled_actions,
    target_low,
    target_high,
    learning_rate,
    error_bound,
    td,
):
    """`batch_step` on a tuple of weight arrays, writing the TD errors into `td`."""
    n_layers = len(weights)
    in_width = inputs.shape[2]
    state_width = in_width - 2
    units = in_width
    for w in weights:
        units = max(units, w.shape[2])
    act = np.zeros((n_layers + 1, units, BLOCK), F)
    delta = np.zeros((2, units, BLOCK), F)
    state_part = np.zeros((units, BLOCK), F)
    # one allocation for every layer's partial sums (a list of arrays would hide from LLVM that
    # they never alias the activations, and keep the sums below from being vectorised)
    offsets = np.zeros(n_layers + 1, np.int64)
    for layer in range(n_layers):
        offsets[layer + 1] = offsets[layer] + weights[layer].shape[1] * weights[layer].shape[2]
    grad = np.zeros((offsets[n_layers], LANES), F)
    target = np.zeros(BLOCK, F)
    best = np.zeros(BLOCK, F)
    rows = np.zeros(BLOCK, np.int64)
    for t in range(valid.shape[0]):
        grad[:] = F(0.0)
        next_row = 0
        while next_row < n_samples:
            count = 0
            while count < BLOCK and next_row < n_samples:
                if valid[t, next_row]:
                    rows[count] = next_row
                    count += 1
                next_row += 1
            if count == 0:
                break

            # targets: the best next Q over the discretised actions. The first layer's sums
            # over s' are shared by every action, which then adds its own rows (a, then the
            # bias): the same sums in the same order as the whole layer's
            x = act[0]
            for i in range(state_width):
                for k in range(BLOCK):
                    x[i, k] = F(0.0)
            for k in range(count):
                for i in range(state_width):
                    x[i, k] = next_inputs[t, rows[k], i]
            first = weights[0]
            n_first = first.shape[2] - 1 if n_layers > 1 else first.shape[2]
            for o in range(n_first):
                _accumulate(state_part, o, x, state_width, first[t, :, o])
            for a in range(scaled_actions.size):
                action, h = scaled_actions[a], act[1]
                for o in range(n_first):
                    w_action, w_bias = first[t, state_width, o], first[t, state_width + 1, o]
                    for k in range(BLOCK):
                        h[o, k] = state_part[o, k] + w_action * action + w_bias
                if n_layers > 1:
                    for o in range(n_first):
                        for k in range(BLOCK):
                            h[o, k] = rational_tanh(h[o, k])
                    for k in range(BLOCK):
                        h[n_first, k] = F(1.0)
                _forward(weights, t, act, 1)
                q = act[n_layers, 0]
                for k in range(BLOCK):
                    best[k] = q[k] if a == 0 else max(best[k], q[k])
            for k in range(count):
                s = rows[k]
                y = _discounted(best[k], discount[t, s]) + reward[t, s]
                target[k] = min(max(y, target_low), target_high)
            for k in range(count, BLOCK):
                target[k] = F(0.0)

            # forward at (s, a), TD errors, back-propagation into the gradient sums
            for i in range(in_width):
                for k in range(BLOCK):
                    x[i, k] = F(0.0)
            for k in range(count):
                for i in range(in_width):
                    x[i, k] = inputs[t, rows[k], i]
            _forward(weights, t, act, 0)
            d = delta[0]
            for k in range(BLOCK):
                d[0, k] = act[n_layers, 0, k] - target[k]
            for k in range(count):
                td[t, rows[k]] = d[0, k]
            for k in range(count, BLOCK):
                d[0, k] = F(0.0)  # padding learns nothing
            for k in range(count):  # the Huber loss's gradient; inf: none
                d[0, k] = min(max(d[0, k], -error_bound), error_bound)

            cur = 0
            for layer in range(n_layers - 1, -1, -1):
                w = weights[layer]
                n_in, n_out = w.shape[1], w.shape[2]
                h = act[layer]
                d = delta[cur]
                g = grad[offsets[layer] : offsets[layer + 1]].reshape((n_in, n_out, LANES))
                n_learnt = n_out - 1 if layer < n_layers - 1 else n_out  # not the constant unit
                for i in range(n_in):
                    for o in range(n_learnt):
                        for j in range(LANES):
                            acc = g[i, o, j] + h[i, j] * d[o, j]
                            acc += h[i, LANES + j] * d[o, LANES + j]
                            acc += h[i, 2 * LANES + j] * d[o, 2 * LANES + j]
                            g[i, o, j] = acc + h[i, 3 * LANES + j] * d[o, 3 * LANES + j]
                if layer > 0:
                    # the errors of the layer below; its constant unit's is zero (1 − 1²)
                    back, n_units = delta[1 - cur], n_in - 1
                    i = 0
                    while i + 2 <= n_units:
                        _accumulate2(back, i, d, n_out, w[t, i], w[t, i + 1])
                        i += 2
                    if i < n_units:
                        _accumulate(back, i, d, n_out, w[t, i])
                    for i in range(n_units):
                        for k in range(BLOCK):
                            back[i, k] *= F(1.0) - h[i, k] * h[i, k]
                    for k in range(BLOCK):
                        back[n_units, k] = F(0.0)
                    cur = 1 - cur
        for layer in range(n_layers):
            w = weights[layer]
            g = grad[offsets[layer] : offsets[layer + 1]].reshape((w.shape[1], w.shape[2], LANES))
            for i in range(w.shape[1]):
                for o in range(w.shape[2]):
                    s = F(0.0)
                    for j in range(LANES):
                        s += g[i, o, j]
                    w[t, i, o] -= learning_rate * s


def supports(weights: list[torch.Tensor]) -> bool:
    """Whether the fused step handles these augmented layers (CPU, float32, contiguous)."""
    return all(
        w.device.type == "cpu" and w.is_contiguous() and w.numpy().dtype == np.float32
        for w in weights
    )


def batch_step(
    weights: list[torch.Tensor],
    inputs: NDArray[np.float32],
    next_inputs: NDArray[np.float32],
    reward: NDArray[np.float32],
    discount: NDArray[np.float32],
    valid: NDArray[np.bool_],
    n_samples: int,
    scaled_actions: NDArray[np.float32],
    target_range: tuple[float, float],
    learning_rate: float,
    error_bound: float,
) -> NDArray[np.float32]:
    """`SONQL._step` in place on `weights` over the samples [:, :n_samples] of the arrays
    (each (T, capacity, ...): inputs [s, a, 1], next_inputs [s', 1]); returns the TD errors
    (T, n_samples), zero where not valid, unclipped (`error_bound` bounds them in the gradient
    only)."""
    td = np.zeros(valid.shape, np.float32)
    _batch_step(
        tuple(w.numpy() for w in weights),
        inputs,
        next_inputs,
        reward,
        discount,
        valid,
        n_samples,
        scaled_actions,
        np.float32(target_range[0]),
        np.float32(target_range[1]),
        np.float32(learning_rate),
        np.float32(error_bound),
        td,
    )
    return td[:, :n_samples]

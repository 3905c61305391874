"""The batch SONQL step (`SONQL._step`) fused, in numba: the CPU's update.

Each trial's valid samples go through targets, forward pass, TD error and back-propagation in
blocks of BLOCK that stay in L1, unit-major, with a rational tanh; the first layer's sums over
s' are shared by the target's actions. Numba compiles the one source with LLVM for the host
CPU (x86-64, aarch64: no C compiler on the host, no architecture's intrinsics) and caches the
machine code on disk (`NUMBA_CACHE_DIR` for a service). Its arithmetic is IEEE's, with
multiply-adds fused where the CPU has them; a CPU without FMA rounds those in two steps, and
its single trials follow the last bits (their statistics do not). An emulated aarch64 gives
this host's bits (`bench/aarch64.sh`).

It replaced a C kernel (`batch_step.c`, built with gcc at first use) that it matches bit for
bit on this project's runs, the weights after 25 trials × 4,000 iterations included, in
≈ 0.93× its time (docs/results.md). What made LLVM compile it as gcc did the C (a first
version ran 6× slower, a second 1.2×):
- `error_model="numpy"` (else every division checks for zero, and tanh stays scalar);
- every dense layer's sums in 64 named accumulators, one per sample of a block (`_generate`:
  the functions are written out by code), so they stay in registers across the inputs, as
  C's 8 vectors did. LLVM cannot keep a row of sums in memory in registers (it cannot tell
  that the row and the input rows never overlap); 64 scalars it packs into 8 vectors with its
  SLP vectoriser, which numba leaves off by default: `_with_slp` turns it on while this
  kernel compiles;
- SLP does not move a load past a store it cannot tell apart, so every value a row of stores
  needs is read before the first of them (the errors' 1 − h², h[i] in the gradient sums);
- the gradient sums in 8 lanes, sample j of a block into lane j mod 8, in C's order.

Same arithmetic as the torch step: targets r + γ·max_a' Q(s', a') clamped to
[target_low, target_high], TD error Q(s, a) − y on valid samples only, one step of α on
½ Σ td² with every gradient taken at the weights before the step, each error clipped to
±error_bound in the gradient (the Huber loss; infinity for none). Layers are the augmented
matrices of `torch_network.augment` (in + 1 rows, the last one the bias; hidden layers carry
a constant unit), (trials, in, out).
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit
from numba.core import config
from numba.core.compiler_lock import global_compiler_lock
from numpy.typing import NDArray

from sonqld.core.identity import same_objects

if TYPE_CHECKING:  # the tensors come in as arguments: importing this module needs no torch
    import torch

BLOCK = 64
"""Samples a block: 8 vectors of 8 floats (AVX2), enough independent sums to hide latency."""
LANES = 8
"""Partial sums each gradient element keeps across a trial's blocks: lane j sums the samples
j, j + 8, ..., j + 56 of each block, in that order (the C kernel's vectors')."""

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
    This kernel's; the greedy evaluation runs its operations 32 wide (`evaluation._tanh_block`)."""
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


def _generate() -> dict[str, Any]:
    """The inner loops with one named value per sample of a block (or lane of a sum), for
    LLVM's SLP vectoriser to pack into vector registers:

    - `_sums(out, o, inp, n, w, t, col)`: out[o] = Σ_{j<n} w[t, j, col] · inp[j] (a layer's
      output o over a block, summed in the order of j);
    - `_errors(out, o, inp, n, w, t, row, h)`: out[o] = (Σ_{j<n} w[t, row, j] · inp[j]) ·
      (1 − h[o]²) (the errors of a layer's input o);
    - `_gradients(g, i, n_learnt, h, d)`: g[i, o] += Σ over the block's 8 vectors of h[i] ·
      d[o] for o < n_learnt, lane by lane (h[i] read once for every o).
    """
    acc = range(BLOCK)

    def summing(signature: str, weight: str) -> list[str]:
        """A function's head and its sums a_k = Σ_{j<n} weight · inp[j, k]."""
        lines = [f"def {signature}:", *(f"    a{k} = F(0.0)" for k in acc)]
        lines += ["    for j in range(n):", f"        wj = {weight}", "        x = inp[j]"]
        return lines + [f"        a{k} += wj * x[{k}]" for k in acc]

    sums = summing("_sums(out, o, inp, n, w, t, col)", "w[t, j, col]")
    sums += ["    y = out[o]"]
    sums += [f"    y[{k}] = a{k}" for k in acc]
    errors = summing("_errors(out, o, inp, n, w, t, row, h)", "w[t, row, j]")
    errors += ["    g = h[o]"]
    errors += [f"    b{k} = a{k} * (F(1.0) - g[{k}] * g[{k}])" for k in acc]
    errors += ["    y = out[o]"]
    errors += [f"    y[{k}] = b{k}" for k in acc]
    grads = ["def _gradients(g, i, n_learnt, h, d):", "    x = h[i]", "    gi = g[i]"]
    grads += [f"    x{k} = x[{k}]" for k in acc]
    grads += ["    for o in range(n_learnt):", "        y = gi[o]", "        e = d[o]"]
    grads += [f"        s{j} = y[{j}]" for j in range(LANES)]
    for v in range(BLOCK // LANES):
        grads += [f"        s{j} += x{v * LANES + j} * e[{v * LANES + j}]" for j in range(LANES)]
    grads += [f"        y[{j}] = s{j}" for j in range(LANES)]
    # defined in this module (numba's cache finds a function's globals by its module's name)
    namespace: dict[str, Any] = {"__name__": __name__, "F": F}
    exec("\n\n".join("\n".join(f) for f in (sums, errors, grads)) + "\n", namespace)
    jit = njit(inline="always", error_model="numpy", fastmath={"contract"})
    return {name: jit(namespace[name]) for name in ("_sums", "_errors", "_gradients")}


_generated = _generate()
_sums, _errors, _gradients = (_generated[n] for n in ("_sums", "_errors", "_gradients"))


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def _dense(w, t, n_in, n_out, inp, out, hidden):  # type: ignore[no-untyped-def]
    """out[o] = Σ_i w[t, i, o] · inp[i] for a block; a hidden layer applies tanh and sets its
    last unit, the constant one, to exactly 1."""
    n_computed = n_out - 1 if hidden else n_out
    for o in range(n_computed):
        _sums(out, o, inp, n_in, w, t, o)
    if hidden:
        for o in range(n_computed):
            for k in range(BLOCK):
                out[o, k] = rational_tanh(out[o, k])
        for k in range(BLOCK):
            out[n_out - 1, k] = F(1.0)


@njit(inline="always", error_model="numpy", fastmath={"contract"})
def _forward(weights, t, act, first):  # type: ignore[no-untyped-def]
    """Layers `first`.. of the network: act[l] holds layer l's input; Q ends in act[L][0]."""
    n_layers = len(weights)
    for layer in range(first, n_layers):
        w = weights[layer]
        _dense(w, t, w.shape[1], w.shape[2], act[layer], act[layer + 1], layer < n_layers - 1)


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
                _sums(state_part, o, x, state_width, first, t, o)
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
            # γ·best rounded before the reward is added, as torch does: the product and the
            # sum in loops of their own (LLVM fuses a multiply and an add into one rounding
            # within one block of code, even where the multiply's function has no fastmath)
            for k in range(count):
                target[k] = best[k] * discount[t, rows[k]]
            for k in range(count):
                y = target[k] + reward[t, rows[k]]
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
                    _gradients(g, i, n_learnt, h, d)
                if layer > 0:
                    # the errors of the layer below; its constant unit's is zero (1 − 1²)
                    back, n_units = delta[1 - cur], n_in - 1
                    for i in range(n_units):
                        _errors(back, i, d, n_out, w, t, i, h)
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


@contextlib.contextmanager
def _with_slp() -> Iterator[None]:
    """LLVM's SLP vectoriser on for what numba compiles meanwhile (numba reads the setting as
    it builds each pass pipeline, and keeps a value set here until a NUMBA_ variable changes);
    under numba's compiler lock, so no other thread's compilation sees it."""
    with global_compiler_lock:
        before = getattr(config, "SLP_VECTORIZE", None)  # a numba without it: only slower
        config.SLP_VECTORIZE = 1  # type: ignore[attr-defined]
        try:
            yield
        finally:
            if before is None:
                del config.SLP_VECTORIZE  # type: ignore[attr-defined]
            else:
                config.SLP_VECTORIZE = before  # type: ignore[attr-defined]


_compiled: set[tuple[object, ...]] = set()
"""The argument kinds `_batch_step` was called with (and so compiled or loaded for) under
`_with_slp`: any other kind compiles there on its first call."""
_last_arrays: tuple[object, ...] = ()
"""The arrays of the last call, whose kind is in `_compiled`: a learner steps the same arrays
every iteration, and telling their kind costs more than the check by identity."""


def supports(weights: list[torch.Tensor]) -> bool:
    """Whether the fused step handles these augmented layers (CPU, float32, contiguous)."""
    return all(  # float32: the only 4-byte floating-point dtype (torch is not imported here)
        w.device.type == "cpu"
        and w.is_contiguous()
        and w.dtype.is_floating_point
        and not w.dtype.is_complex
        and w.element_size() == 4
        for w in weights
    )


def batch_step(
    weights: Sequence[NDArray[np.float32]],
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
    """`SONQL._step` in place on `weights` (the augmented layers' numpy views) over the
    samples [:, :n_samples] of the arrays (each (T, capacity, ...): inputs [s, a, 1],
    next_inputs [s', 1]); returns the TD errors (T, n_samples), zero where not valid,
    unclipped (`error_bound` bounds them in the gradient only)."""
    td = np.zeros(valid.shape, np.float32)
    arguments = (
        tuple(weights),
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
    global _last_arrays
    if not 0 <= n_samples <= valid.shape[1]:  # the kernel reads valid[:, :n_samples] unchecked
        raise ValueError(f"{n_samples} samples of a capacity of {valid.shape[1]}")
    arrays = (*weights, inputs, next_inputs, reward, discount, valid, scaled_actions)
    if same_objects(arrays, _last_arrays):
        _batch_step(*arguments)
        return td[:, :n_samples]
    _check(arguments[0], *arguments[1:6])
    _run(arguments)
    _last_arrays = arrays
    return td[:, :n_samples]


def _run(arguments: tuple[Any, ...]) -> None:
    """`_batch_step` on checked arguments, compiled under `_with_slp` for a new kind."""
    views = (*arguments[0], *arguments[1:6], arguments[7])
    kind = (
        len(arguments[0]),
        *((a.dtype, a.ndim, a.flags.c_contiguous, a.flags.writeable) for a in views),
    )
    with contextlib.nullcontext() if kind in _compiled else _with_slp():
        _batch_step(*arguments)
    _compiled.add(kind)


def _check(
    weights: tuple[NDArray[np.float32], ...],
    inputs: NDArray[np.float32],
    next_inputs: NDArray[np.float32],
    reward: NDArray[np.float32],
    discount: NDArray[np.float32],
    valid: NDArray[np.bool_],
) -> None:
    """Refuse arrays the kernel would misread: it checks no bounds (numba's default)."""
    n_nets, capacity = valid.shape
    width = weights[0].shape[1]  # [s, a, 1]
    expected = {
        "inputs": (inputs, np.float32, (n_nets, capacity, width)),
        "next_inputs": (next_inputs, np.float32, (n_nets, capacity, width - 1)),
        "reward": (reward, np.float32, (n_nets, capacity)),
        "discount": (discount, np.float32, (n_nets, capacity)),
        "valid": (valid, np.bool_, (n_nets, capacity)),
    }
    for name, (a, dtype, shape) in expected.items():
        if a.dtype != dtype or a.shape != shape or not a.flags.c_contiguous:
            raise ValueError(
                f"{name}: the compiled step needs a C-contiguous {np.dtype(dtype)} array "
                f"{shape}, got {a.dtype} {a.shape}"
            )
    for i, w in enumerate(weights):
        if (
            w.dtype != np.float32
            or w.ndim != 3
            or not w.flags.c_contiguous
            or not w.flags.writeable
        ):
            raise ValueError(
                f"layer {i}: the compiled step needs a writeable C-contiguous float32 array "
                f"(trials, in + 1, out), got {w.dtype} {w.shape}"
            )
    chained = all(a.shape[2] == b.shape[1] for a, b in itertools.pairwise(weights))
    if not chained or weights[-1].shape[2] != 1 or {w.shape[0] for w in weights} != {n_nets}:
        raise ValueError(
            f"the compiled step needs chained layers for {n_nets} nets ending in one output, "
            f"got {[w.shape for w in weights]}"
        )

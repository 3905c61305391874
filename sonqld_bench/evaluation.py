"""Greedy-policy evaluation on the mountain car.

The paper's figure of merit is the average episode length (steps to the goal, 200 when the
goal is not reached) over random-start episodes of the greedy policy. `greedy_lengths` runs
the episodes of many networks in a numba kernel (`_greedy_kernel`: no C compiler, the same
code on x86-64 and aarch64); `greedy_lengths_torch` is the earlier numpy/torch loop, kept as
its reference in the tests and for networks the kernel does not take.

Two kinds of start sets: `fixed_starts(n)`, the same for every method (paired differences),
and `fresh_starts(seed, n)`, drawn afresh per trial from the start distribution: only the
latter gives an unbiased estimate of the expected episode length (docs/results.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from sonqld.core.batch_kernel import (
    P1,
    P3,
    P5,
    P7,
    P9,
    P11,
    P13,
    Q0,
    Q2,
    Q4,
    Q6,
    TANH_CLAMP,
    _with_slp,
)
from sonqld.core.config import SONQLConfig
from sonqld.core.network import Layers

Policy = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.int64]]
"""Maps positions and velocities (n,) to action indices (n,) into `mountain_car.ACTIONS`."""

FORCES = np.asarray(mc.ACTIONS)


def episode_lengths(
    policy: Policy, position: NDArray[np.float64], velocity: NDArray[np.float64]
) -> NDArray[np.int64]:
    """Run one episode from each start with `policy`; return each episode's length (≤ 200)."""
    p, v = position.copy(), velocity.copy()
    length = np.full(p.shape, mc.MAX_STEPS, dtype=np.int64)
    running = np.arange(p.size)
    for step in range(1, mc.MAX_STEPS + 1):
        action = policy(p[running], v[running])
        p_next, v_next, goal = mc.step_batch(p[running], v[running], FORCES[action])
        p[running], v[running] = p_next, v_next
        length[running[goal]] = step
        running = running[~goal]
        if running.size == 0:
            break
    return length


@numba.njit(cache=True, inline="always")
def car_step(position: float, velocity: float, force: float) -> tuple[float, float]:
    """`mountain_car.step_batch` for one car inside numba kernels: the same operations in the
    same order, so the same bits wherever numpy's cos is the C library's (on AVX-512 CPUs
    numpy has its own vector cos, which can differ in the last bit). numba's on-disk cache
    does not see an edit here from the kernels of other files that call it
    (`qlearning`): clear their __pycache__ after one."""
    v = velocity + force * mc.FORCE + np.cos(3.0 * position) * (-mc.GRAVITY)
    v = min(max(v, -mc.MAX_SPEED), mc.MAX_SPEED)
    p = min(max(position + v, mc.MIN_POSITION), mc.MAX_POSITION)
    if p == mc.MIN_POSITION and v < 0.0:
        v = 0.0
    return p, v


@numba.njit(cache=True)
def car_steps(
    state: NDArray[np.float64], force: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """`mountain_car.step_batch` on states (n, 2) of [p, v], in one call: (next states, goal)."""
    next_state = np.empty_like(state)
    goal = np.empty(state.shape[0], np.bool_)
    for i in range(state.shape[0]):
        p, v = car_step(state[i, 0], state[i, 1], force[i])
        next_state[i, 0], next_state[i, 1] = p, v
        goal[i] = p >= mc.GOAL_POSITION
    return next_state, goal


def fixed_starts(n: int, seed: int = 2003) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A reproducible set of `n` random starts, shared by every method's final evaluation."""
    return mc.random_starts(np.random.default_rng(seed), n)


def fresh_starts(
    seed: tuple[int, ...] | int, n: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`n` starts drawn afresh from the start distribution with their own seed (one per trial)."""
    return mc.random_starts(np.random.default_rng(seed), n)


def greedy_lengths(
    layers: Layers,
    config: SONQLConfig,
    position: NDArray[np.float64],
    velocity: NDArray[np.float64],
) -> NDArray[np.int64]:
    """Episode lengths of each network's greedy policy: layers batched (T, ...), starts (T, E).

    The numba kernel where it applies (tanh hidden layers of one width, one state of two
    variables: the mountain car), else `greedy_lengths_torch`. Both act on float32 Q values of
    the scaled state (float64 dynamics); they differ only where two actions' Q values tie
    within float32 rounding (tanh: a rational approximation within 3e-7 here, 2σ(2h) − 1 in
    torch).
    """
    if config.n_actions > FORCES.size:
        raise ValueError(
            f"the mountain car has {FORCES.size} actions, the config {config.n_actions}"
        )
    widths = {w.shape[1] for w, _ in layers[:-1]}
    if len(widths) != 1 or layers[0][0].shape[2] != 3 or len(config.state_low) != 2:
        return greedy_lengths_torch(layers, config, position, velocity)
    w1, b1 = layers[0]
    hidden = layers[1:-1]
    n_nets, width = w1.shape[0], w1.shape[1]
    wh = np.zeros((n_nets, len(hidden), width, width), np.float32)
    bh = np.zeros((n_nets, len(hidden), width), np.float32)
    for i, (w, b) in enumerate(hidden):
        wh[:, i], bh[:, i] = w, b
    wo, bo = layers[-1]
    actions = config.scale_action(config.actions()).astype(np.float32)
    network = (
        np.ascontiguousarray(w1, np.float32),
        np.ascontiguousarray(b1, np.float32),
        wh,
        bh,
        np.ascontiguousarray(wo[:, 0, :], np.float32),
        np.ascontiguousarray(bo[:, 0], np.float32),
        actions,
        FORCES[: actions.size].astype(np.float64),
        np.asarray(config.state_low, np.float64),
        np.asarray(config.state_high, np.float64),
    )
    # every car that hits the left wall stops there, in the one state (MIN_POSITION, 0), so
    # each network's episode from that state is run once and ends all of theirs: about a third
    # of the steps of a learnt policy's episodes (the same lengths: the policy is deterministic)
    from_wall = np.full((n_nets, 1), -1, np.int64)
    wall = np.full((n_nets, 1), mc.MIN_POSITION), np.zeros((n_nets, 1))
    _run_kernel(actions.size, *network, *wall, from_wall, from_wall[:, 0].copy())
    lengths = np.empty(position.shape, np.int64)
    _run_kernel(
        actions.size,
        *network,
        np.ascontiguousarray(position, np.float64),
        np.ascontiguousarray(velocity, np.float64),
        lengths,
        from_wall[:, 0],
    )
    return lengths


LANES = 64
"""Episodes the kernel advances side by side per network (its innermost loops run over them)."""

TANH_WIDTH = 32
"""Floats `_tanh_block` takes at a time: four AVX2 vectors, whose four chains of dependent
operations the CPU runs interleaved (a loop of tanh that LLVM vectorises runs one vector at a
time: ≈ 1.7x slower). A divisor of LANES, so that blocks tile every layer."""
assert LANES % TANH_WIDTH == 0, "the kernel's blocks of tanh tile every layer's lanes"


@intrinsic
def _tanh_block(typingctx, array, start):  # type: ignore[no-untyped-def]
    """array.flat[start : start + TANH_WIDTH] = rational_tanh(...) in place (a C-contiguous
    float32 array): `rational_tanh`'s operations in its order, plain IEEE (no fused
    multiply-adds), as LLVM vector instructions TANH_WIDTH floats wide. No bounds are checked:
    the callers step `start` by TANH_WIDTH over arrays whose size it divides. numba's on-disk
    cache does not see an edit to `batch_kernel`'s constants, baked in here: clear this file's
    __pycache__ after one."""
    if not (
        isinstance(array, types.Array) and array.dtype == types.float32 and array.layout == "C"
    ):
        return None
    if not isinstance(start, types.Integer):
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        vector = ir.VectorType(ir.FloatType(), TANH_WIDTH)

        def splat(c: np.float32) -> ir.Constant:
            return ir.Constant(vector, [float(c)] * TANH_WIDTH)

        pointer = builder.bitcast(builder.gep(data, [args[1]]), vector.as_pointer())
        x = builder.load(pointer, align=4)
        low, high = splat(-TANH_CLAMP), splat(TANH_CLAMP)
        x = builder.select(builder.fcmp_ordered(">", low, x), low, x)  # max(x, -clamp)
        x = builder.select(builder.fcmp_ordered("<", high, x), high, x)  # min(x, clamp)
        x2 = builder.fmul(x, x)
        p = builder.fadd(builder.fmul(x2, splat(P13)), splat(P11))
        for c in (P9, P7, P5, P3, P1):
            p = builder.fadd(builder.fmul(p, x2), splat(c))
        q = builder.fadd(builder.fmul(x2, splat(Q6)), splat(Q4))
        for c in (Q2, Q0):
            q = builder.fadd(builder.fmul(q, x2), splat(c))
        builder.store(builder.fdiv(builder.fmul(x, p), q), pointer, align=4)
        return context.get_dummy_value()

    return types.void(array, start), codegen


def _generate_lane_sums() -> Callable[..., None]:
    """`_lane_sums(out, inputs, weights, bias, n)`: out[e] = bias + Σ_{u<n} weights[u] ·
    inputs[u, e] for the LANES lanes e, summed in the order of u, in one named accumulator a
    lane (as `batch_kernel._generate`'s): LLVM keeps them in registers across the inputs and
    its SLP vectoriser packs them into vectors (a row of sums in memory it cannot keep in
    registers: it cannot tell that the row and the inputs never overlap)."""
    code = ["def _lane_sums(out, inputs, weights, bias, n):"]
    code += [f"    a{e} = bias" for e in range(LANES)]
    code += ["    for u in range(n):", "        w = weights[u]", "        x = inputs[u]"]
    code += [f"        a{e} += w * x[{e}]" for e in range(LANES)]
    code += [f"    out[{e}] = a{e}" for e in range(LANES)]
    namespace: dict[str, Any] = {"__name__": __name__}
    exec("\n".join(code) + "\n", namespace)
    return numba.njit(inline="always", error_model="numpy")(namespace["_lane_sums"])


_lane_sums = _generate_lane_sums()


@functools.cache
def _greedy_kernel(n_actions: int) -> Callable[..., None]:
    """The kernel for `n_actions` actions (compiled once per count, cached on disk as numba
    caches any function; `_run_kernel` compiles it). Each layer's pre-activations for every
    action's copy of the lanes, h[a, u, e] (unit u of lane e under action a), then tanh on
    all of them, TANH_WIDTH at a time."""

    @numba.njit(cache=True, error_model="numpy")
    def kernel(
        w1: NDArray[np.float32],
        b1: NDArray[np.float32],
        wh: NDArray[np.float32],
        bh: NDArray[np.float32],
        wo: NDArray[np.float32],
        bo: NDArray[np.float32],
        actions: NDArray[np.float32],
        forces: NDArray[np.float64],
        state_low: NDArray[np.float64],
        state_high: NDArray[np.float64],
        position: NDArray[np.float64],
        velocity: NDArray[np.float64],
        lengths: NDArray[np.int64],
        from_wall: NDArray[np.int64],
    ) -> None:
        """Each network's episodes from its starts, LANES at a time: a lane whose episode ends
        takes the next start, so the lanes stay full until the starts run out. A car that
        stops at the left wall ends its episode at once, from_wall[t] steps later (at most
        MAX_STEPS), where that length is known (≥ 0). Plain IEEE arithmetic (no fastmath), so
        the Q values do not depend on the CPU."""
        n_nets, n_episodes = position.shape
        n_hidden, width = wh.shape[1], w1.shape[1]
        p = np.zeros(LANES)
        v = np.zeros(LANES)
        steps = np.zeros(LANES, np.int64)
        episode = np.zeros(LANES, np.int64)
        s0 = np.zeros(LANES, np.float32)
        s1 = np.zeros(LANES, np.float32)
        state_part = np.zeros((width, LANES), np.float32)
        h = np.zeros((n_actions, width, LANES), np.float32)
        h_next = np.zeros((n_actions, width, LANES), np.float32)
        q = np.zeros((n_actions, LANES), np.float32)
        span0, span1 = state_high[0] - state_low[0], state_high[1] - state_low[1]
        for t in range(n_nets):
            next_start = 0
            for lane in range(LANES):
                if next_start < n_episodes:
                    episode[lane] = next_start
                    p[lane] = position[t, next_start]
                    v[lane] = velocity[t, next_start]
                    next_start += 1
                else:
                    episode[lane] = -1
                steps[lane] = 0
            running = min(LANES, n_episodes)
            while running > 0:
                for lane in range(LANES):
                    # SONQLConfig.scale_state, then float32
                    s0[lane] = np.float32(2.0 * (p[lane] - state_low[0]) / span0 - 1.0)
                    s1[lane] = np.float32(2.0 * (v[lane] - state_low[1]) / span1 - 1.0)
                # the first layer: the state's share is the same for every action
                for u in range(width):
                    wp, wv = w1[t, u, 0], w1[t, u, 1]
                    for lane in range(LANES):
                        state_part[u, lane] = s0[lane] * wp + s1[lane] * wv
                for a in range(n_actions):
                    for u in range(width):
                        c = b1[t, u] + actions[a] * w1[t, u, 2]
                        for lane in range(LANES):
                            h[a, u, lane] = state_part[u, lane] + c
                for i in range(0, h.size, TANH_WIDTH):
                    _tanh_block(h, i)  # type: ignore[call-arg]
                for k in range(n_hidden):
                    for a in range(n_actions):
                        for o in range(width):
                            _lane_sums(h_next[a, o], h[a], wh[t, k, o], bh[t, k, o], width)
                    for i in range(0, h_next.size, TANH_WIDTH):
                        _tanh_block(h_next, i)  # type: ignore[call-arg]
                    h, h_next = h_next, h
                for a in range(n_actions):
                    _lane_sums(q[a], h[a], wo[t], bo[t], width)
                for lane in range(LANES):
                    if episode[lane] < 0:
                        continue
                    best, best_q = 0, q[0, lane]  # the first of equal maxima, as argmax
                    for a in range(1, n_actions):
                        if q[a, lane] > best_q:
                            best, best_q = a, q[a, lane]
                    x, speed = car_step(p[lane], v[lane], forces[best])
                    steps[lane] += 1
                    at_wall = x == mc.MIN_POSITION and speed == 0.0 and from_wall[t] >= 0
                    if at_wall:
                        steps[lane] = min(steps[lane] + from_wall[t], mc.MAX_STEPS)
                    if at_wall or x >= mc.GOAL_POSITION or steps[lane] == mc.MAX_STEPS:
                        lengths[t, episode[lane]] = steps[lane]
                        steps[lane] = 0
                        if next_start < n_episodes:
                            episode[lane] = next_start
                            x, speed = position[t, next_start], velocity[t, next_start]
                            next_start += 1
                        else:
                            episode[lane] = -1
                            running -= 1
                    p[lane], v[lane] = x, speed

    return kernel


_compiled: set[tuple[object, ...]] = set()
"""The kinds of argument `_greedy_kernel`'s kernels were compiled (or loaded) for under
`_with_slp`."""


def _run_kernel(n_actions: int, *arguments: object) -> None:
    """The kernel for `n_actions` on `arguments`, compiled with LLVM's SLP vectoriser on
    (`batch_kernel._with_slp`: it packs `_lane_sums`' accumulators; ≈ 3x slower without)
    before its first call with their types."""
    kernel: Any = _greedy_kernel(n_actions)  # a numba dispatcher
    kind = (n_actions, *(numba.typeof(a) for a in arguments))
    if kind not in _compiled:
        with _with_slp():
            kernel.compile(kind[1:])
        _compiled.add(kind)
    kernel(*arguments)


def greedy_lengths_torch(
    layers: Layers,
    config: SONQLConfig,
    position: NDArray[np.float64],
    velocity: NDArray[np.float64],
) -> NDArray[np.int64]:
    """Episode lengths of each network's greedy policy: layers batched (T, ...), starts (T, E).

    All T × E episodes run side by side; finished ones are dropped as they end (each trial's
    running episodes are kept at the front of its row), so the cost follows the episodes still
    running, not the 200-step bound. It imports torch (≈ 1.4 s) only when called: the
    benchmark's main process, which only schedules, never needs it.
    """
    import torch

    from sonqld.core.torch_network import augment, q_all_actions

    weights = augment(layers)
    n_nets, n_episodes = position.shape
    actions = torch.tensor(config.scale_action(config.actions()), dtype=torch.float32)
    forces = FORCES[: actions.numel()]
    p, v = position.copy(), velocity.copy()
    column = np.broadcast_to(np.arange(n_episodes), (n_nets, n_episodes)).copy()
    running = np.ones((n_nets, n_episodes), bool)
    length = np.full((n_nets, n_episodes), mc.MAX_STEPS, dtype=np.int64)
    rows = np.arange(n_nets)[:, None]
    for step in range(1, mc.MAX_STEPS + 1):
        scaled = config.scale_state(np.stack([p, v], axis=-1))
        states = np.concatenate([scaled, np.ones_like(scaled[..., :1])], axis=-1)
        with torch.no_grad():
            q = q_all_actions(weights, torch.from_numpy(states.astype(np.float32)), actions)
        action = q.argmax(dim=2).numpy()
        p, v, goal = mc.step_batch(p, v, forces[action])
        finished = goal & running
        length[rows, column] = np.where(finished, step, length[rows, column])
        running &= ~goal
        if not running.any():
            break
        order = np.argsort(~running, axis=1, kind="stable")[:, : running.sum(axis=1).max()]
        p, v = p[rows, order], v[rows, order]
        column, running = column[rows, order], running[rows, order]
    return length

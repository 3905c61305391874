"""The true optimum of the paper's mountain-car task, bracketed from both sides.

The figure of merit is the average episode length under the paper's random starts (capped at
200). The dynamics are deterministic, so the optimum for each start is its minimum number of
steps to the goal, and the task's optimum is their average. Three independent pieces:

* Upper bound (achievable): min-time value iteration on a (p, v) node grid with bilinear
  interpolation, refined 101² → 1601², and a greedy policy that looks `lookahead` steps ahead
  through the true dynamics and scores the leaves with the interpolated values. Its episodes
  are run with `evaluation.episode_lengths` (the true plant), so its average is achieved.
* Lower bound (rigorous): the plant abstracted to cells, each cell's image under each action
  over-approximated by interval arithmetic (padded outward). The shortest path to the goal in
  that cell graph, found by a reverse breadth-first search, never exceeds the true minimum of
  any state in the cell.
* Per-start exact search (`cross_check`): breadth-first search over action sequences from a
  start, pruned by the rigorous bound, with only identical states merged, proves (or refutes)
  that the policy's length is the minimum. Where that runs out of room, the same search merging
  states in tiny bins gives the minimum up to that merging.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from sonqld_bench import evaluation
from sonqld_bench.evaluation import Policy

GRID_SIZES = (101, 201, 401, 801, 1601)
"""Node counts per axis of the value-iteration cascade, each warm-started from the last."""
SWEEP_TOL = 1e-2
"""Stop Gauss-Seidel sweeps once no value changes by more than this many steps."""
LOOKAHEAD = 3
LB_CELLS = 2000
"""Cells per axis of the lower-bound abstraction (≈ 500 MB of predecessor lists)."""
MAX_FRONTIER = 300_000
DEDUP_BINS = (1e-4, 1e-5)
"""Position and velocity widths within which the fallback search merges states."""

_P0, _P1 = mc.MIN_POSITION, mc.GOAL_POSITION
_V0, _V1 = -mc.MAX_SPEED, mc.MAX_SPEED
_FORCES = np.asarray(mc.ACTIONS)
_PAD = 1e-12
"""Outward padding of every interval bound: far above float64 rounding at these magnitudes."""
_CAP = mc.MAX_STEPS
"""Lower bounds saturate here: an episode never counts more than 200 steps."""


FRESH_SEED = (2003, 4)
"""Seed of the optimum's fresh starts (`fixed_starts(100_000)` would begin with the 10k set)."""


@dataclass
class OptimumResult:
    """The optimum's figures: achieved (upper bound) and proven (lower bound) averages."""

    mean_length_10k: float
    """The lookahead policy's average on `evaluation.fixed_starts(10_000)` (achieved)."""
    mean_length_100k: float | None
    """The same on `evaluation.fresh_starts(FRESH_SEED, 100_000)` (`large_starts` of them; None
    for 0): starts drawn apart from the 10k fixed set, an unbiased estimate of the expectation."""
    std_error: float | None
    """Sampling standard error of the 100k average as an estimate of the start distribution's."""
    std_error_10k: float
    lower_bound_10k: float
    """Rigorous: no policy averages less on the 10k fixed starts."""
    lower_bound_100k: float | None
    grid: tuple[int, int]
    convergence: list[tuple[int, float]]
    """(nodes per axis, 10k average of that grid's policy) for each level of the cascade."""
    lookahead: int
    lb_cells: int
    """Cells per axis of `lb_table` (1 for `TRIVIAL_BOUND`)."""
    large_starts: int
    values: NDArray[np.float64]
    """Final value table: interpolated min steps to go on the node grid."""
    lengths_10k: NDArray[np.int64]
    """The policy's length per start: an achieved upper bound on each start's minimum."""
    lower_bounds_10k: NDArray[np.int64]
    """The rigorous lower bound per start."""
    lb_table: NDArray[np.uint8]
    """Per-cell lower bounds (`lb_cells`² over [-1.2, 0.5) × [-0.07, 0.07]) for `min_steps`."""
    wall_s: float
    cpu_s: float
    """CPU seconds of this process: the honest figure when the machine is shared."""

    def with_lower_bound(self, lb_table: NDArray[np.uint8]) -> OptimumResult:
        """The same result with its lower-bound figures taken from `lb_table`
        (`lower_bound_table`): the benchmark computes the table in another worker meanwhile."""
        return dataclasses.replace(self, **_lower_bound_fields(lb_table, self.large_starts))


TRIVIAL_BOUND = np.ones((1, 1), np.uint8)
"""The lower-bound table that says one step everywhere: rigorous, and no evidence at all."""


def _lower_bound_fields(lb_table: NDArray[np.uint8], large_starts: int) -> dict[str, Any]:
    """OptimumResult's lower-bound fields from a table, on the 10k fixed and the fresh starts."""
    p10, v10 = evaluation.fixed_starts(10_000)
    lb10 = _lower_bounds(lb_table, p10, v10)
    lb_100k = None
    if large_starts > 0:
        p100, v100 = evaluation.fresh_starts(FRESH_SEED, large_starts)
        lb_100k = float(_lower_bounds(lb_table, p100, v100).mean())
    return {
        "lower_bound_10k": float(lb10.mean()),
        "lower_bound_100k": lb_100k,
        "lb_cells": lb_table.shape[0],
        "lower_bounds_10k": lb10,
        "lb_table": lb_table,
    }


@dataclass
class CrossCheck:
    """Per-start exact search against the policy on the first `n` of the 10k fixed starts."""

    n: int
    proven_optimal: int
    """Starts where the policy's length is proven minimal (pruned, identical-state search)."""
    shorter_found: int
    """Starts where a search found a shorter action sequence than the policy's."""
    binned_agrees: int
    """Undecided by the exact search; the binned search found nothing shorter."""
    undecided: int
    mean_gap: float
    """Average of (policy length - shortest length found) over the n starts."""
    max_gap: int
    wall_s: float


@njit(cache=True)
def _step(p: float, v: float, a: int) -> tuple[float, float]:
    """One step of `mountain_car.step_batch`, same arithmetic, scalar for numba loops."""
    v2 = v + _FORCES[a] * mc.FORCE + np.cos(3.0 * p) * (-mc.GRAVITY)
    v2 = min(max(v2, _V0), _V1)
    p2 = min(max(p + v2, _P0), mc.MAX_POSITION)
    if p2 == _P0 and v2 < 0.0:
        v2 = 0.0
    return p2, v2


@njit(cache=True)
def _interp(values: NDArray[np.float64], p: float, v: float) -> float:
    """Bilinear interpolation of the node table over [-1.2, 0.5] × [-0.07, 0.07]."""
    n_p, n_v = values.shape
    x = (p - _P0) * ((n_p - 1) / (_P1 - _P0))
    y = (v - _V0) * ((n_v - 1) / (_V1 - _V0))
    i = min(max(int(x), 0), n_p - 2)
    j = min(max(int(y), 0), n_v - 2)
    fx = min(max(x - i, 0.0), 1.0)
    fy = min(max(y - j, 0.0), 1.0)
    return (1.0 - fx) * ((1.0 - fy) * values[i, j] + fy * values[i, j + 1]) + fx * (
        (1.0 - fy) * values[i + 1, j] + fy * values[i + 1, j + 1]
    )


@njit(cache=True)
def _sweep_until(values: NDArray[np.float64], tol: float, max_sweeps: int) -> int:
    """Gauss-Seidel min-time Bellman sweeps in place (alternating direction); returns sweeps.

    T(s) = 1 + min_a [0 if the action reaches the goal else T(f(s, a))], T interpolated.
    """
    n_p, n_v = values.shape
    dp = (_P1 - _P0) / (n_p - 1)
    dv = (_V1 - _V0) / (n_v - 1)
    for sweep in range(max_sweeps):
        delta = 0.0
        for k in range(n_p):
            i = k if sweep % 2 == 0 else n_p - 1 - k
            p = _P0 + i * dp
            for j in range(n_v):
                best = np.inf
                for a in range(3):
                    p2, v2 = _step(p, _V0 + j * dv, a)
                    if p2 >= _P1:
                        best = 0.0
                        break
                    best = min(best, _interp(values, p2, v2))
                new = 1.0 + best
                delta = max(delta, abs(new - values[i, j]))
                values[i, j] = new
        if delta < tol:
            return sweep + 1
    return max_sweeps


@njit(cache=True)
def _resample(values: NDArray[np.float64], n_p: int, n_v: int) -> NDArray[np.float64]:
    """The table interpolated onto a finer node grid: the next level's warm start."""
    out = np.empty((n_p, n_v))
    for i in range(n_p):
        for j in range(n_v):
            out[i, j] = _interp(
                values,
                _P0 + i * (_P1 - _P0) / (n_p - 1),
                _V0 + j * (_V1 - _V0) / (n_v - 1),
            )
    return out


@njit(cache=True)
def _lookahead_actions(
    values: NDArray[np.float64], p: NDArray[np.float64], v: NDArray[np.float64], depth: int
) -> NDArray[np.int64]:
    """Per state, the first action of the best of the 3**depth action sequences.

    A sequence scores its steps to the goal if it gets there, else depth + the interpolated
    value of where it ends; looking ahead through the true dynamics blunts the interpolation
    error at the value function's discontinuities (the swing / no-swing boundaries). Depth
    first, sharing prefixes; ties go to the lexicographically first sequence.
    """
    out = np.empty(p.size, np.int64)
    ps = np.empty(depth + 1)
    vs = np.empty(depth + 1)
    acts = np.zeros(depth, np.int64)
    for k in range(p.size):
        best = np.inf
        out[k] = 0
        ps[0], vs[0] = p[k], v[k]
        acts[0] = 0
        level = 0
        while level >= 0:
            p2, v2 = _step(ps[level], vs[level], acts[level])
            cost = -1.0
            if p2 >= _P1:
                cost = level + 1.0
            elif level + 1 == depth:
                cost = depth + _interp(values, p2, v2)
            if cost < 0.0:
                level += 1
                ps[level], vs[level] = p2, v2
                acts[level] = 0
                continue
            if cost < best:
                best = cost
                out[k] = acts[0]
            acts[level] += 1
            while level >= 0 and acts[level] == 3:
                level -= 1
                if level >= 0:
                    acts[level] += 1
    return out


def optimum_policy(values: NDArray[np.float64], lookahead: int = LOOKAHEAD) -> Policy:
    """The near-optimal policy of a value table (e.g. `OptimumResult.values`)."""

    def policy(p: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.int64]:
        return _lookahead_actions(values, p, v, lookahead)

    return policy


@njit(cache=True)
def _cos_range(lo: float, hi: float) -> tuple[float, float]:
    """Bounds of cos(3p) over p in [lo, hi], padded outward."""
    c1, c2 = np.cos(3.0 * lo), np.cos(3.0 * hi)
    c_min, c_max = min(c1, c2), max(c1, c2)
    for k in range(-2, 3):  # the extrema of cos(3p) at p = kπ/3 inside the track
        if lo <= k * np.pi / 3.0 <= hi:
            if k % 2 == 0:
                c_max = 1.0
            else:
                c_min = -1.0
    return c_min - _PAD, c_max + _PAD


@njit(cache=True)
def _image_cells(
    i: int, j: int, a: int, n_p: int, n_v: int, c_min: float, c_max: float
) -> tuple[int, int, int, int]:
    """Cells (i_lo, i_hi, j_lo, j_hi) covering cell (i, j)'s image under action a.

    i_lo = -1 when some state of the cell may reach the goal. Velocity and position are
    monotone in the cell's v and p bounds except through cos(3p), bounded by `_cos_range`;
    clipping is monotone, and the wall (velocity zeroed) widens the velocity range to 0.
    """
    dp = (_P1 - _P0) / n_p
    dv = (_V1 - _V0) / n_v
    p_lo = _P0 + i * dp - _PAD
    p_hi = _P0 + (i + 1) * dp + _PAD
    v_lo = _V0 + j * dv - _PAD + _FORCES[a] * mc.FORCE - mc.GRAVITY * c_max - _PAD
    v_hi = _V0 + (j + 1) * dv + _PAD + _FORCES[a] * mc.FORCE - mc.GRAVITY * c_min + _PAD
    v_lo = min(max(v_lo, _V0), _V1)
    v_hi = min(max(v_hi, _V0), _V1)
    p2_lo = max(p_lo + v_lo - _PAD, _P0)
    p2_hi = max(p_hi + v_hi + _PAD, _P0)
    if p2_hi >= _P1:
        return -1, 0, 0, 0
    if p2_lo <= _P0:
        v_lo, v_hi = min(v_lo, 0.0), max(v_hi, 0.0)
    return (
        min(int((p2_lo - _P0) / dp), n_p - 1),
        min(int((p2_hi - _P0) / dp), n_p - 1),
        min(max(int((v_lo - _V0) / dv), 0), n_v - 1),
        min(int((v_hi - _V0) / dv), n_v - 1),
    )


@njit(cache=True)
def _cell_lower_bound(n_p: int, n_v: int) -> NDArray[np.uint8]:
    """Rigorous lower bound on the steps to the goal for every state in each cell.

    Cells that may reach the goal in one step get 1; then a breadth-first search backward
    through the over-approximated transitions (stored as predecessor lists) labels every cell
    with its shortest path, which no true trajectory from that cell can beat. Saturates at 200.
    """
    c_lo = np.empty(n_p)
    c_hi = np.empty(n_p)
    dp = (_P1 - _P0) / n_p
    for i in range(n_p):
        c_lo[i], c_hi[i] = _cos_range(_P0 + i * dp - _PAD, _P0 + (i + 1) * dp + _PAD)
    n = n_p * n_v
    lb = np.full(n, _CAP, np.uint8)
    start = np.zeros(n + 1, np.int64)
    queue = np.empty(n, np.int32)
    tail = 0
    for i in range(n_p):  # count predecessors; seed the search with the goal's neighbours
        for j in range(n_v):
            for a in range(3):
                il, ih, jl, jh = _image_cells(i, j, a, n_p, n_v, c_lo[i], c_hi[i])
                if il < 0:
                    if lb[i * n_v + j] != 1:
                        lb[i * n_v + j] = 1
                        queue[tail] = i * n_v + j
                        tail += 1
                    continue
                for x in range(il, ih + 1):
                    for y in range(x * n_v + jl + 1, x * n_v + jh + 2):
                        start[y] += 1
    start = np.cumsum(start)
    fill = start[:-1].copy()
    pred = np.empty(start[n], np.int32)
    for i in range(n_p):
        for j in range(n_v):
            for a in range(3):
                il, ih, jl, jh = _image_cells(i, j, a, n_p, n_v, c_lo[i], c_hi[i])
                if il < 0:
                    continue
                for x in range(il, ih + 1):
                    for y in range(x * n_v + jl, x * n_v + jh + 1):
                        pred[fill[y]] = i * n_v + j
                        fill[y] += 1
    head = 0
    while head < tail:
        c = queue[head]
        head += 1
        steps = lb[c] + 1
        if steps >= _CAP:
            break
        for e in range(start[c], start[c + 1]):
            q = pred[e]
            if lb[q] == _CAP:
                lb[q] = steps
                queue[tail] = q
                tail += 1
    return lb.reshape(n_p, n_v)


@njit(cache=True)
def _lb_lookup(lb: NDArray[np.uint8], p: float, v: float) -> int:
    n_p, n_v = lb.shape
    i = min(int((p - _P0) / ((_P1 - _P0) / n_p)), n_p - 1)
    return int(lb[i, min(int((v - _V0) / ((_V1 - _V0) / n_v)), n_v - 1)])


@njit(cache=True)
def _lower_bounds(
    lb: NDArray[np.uint8], p: NDArray[np.float64], v: NDArray[np.float64]
) -> NDArray[np.int64]:
    out = np.empty(p.size, np.int64)
    for k in range(p.size):
        out[k] = _lb_lookup(lb, p[k], v[k])
    return out


@njit(cache=True)
def _search(
    p0: float,
    v0: float,
    budget: int,
    lb: NDArray[np.uint8],
    bin_p: float,
    bin_v: float,
    max_frontier: int,
) -> tuple[int, int]:
    """Min steps from (p0, v0) if it is ≤ budget, budget + 1 if none is, -1 if undecided.

    Breadth-first over action sequences; a state is dropped when its rigorous lower bound
    exceeds the steps left. With bin_p = 0 only identical states are merged, so the answer is
    exact; otherwise states sharing a (bin_p, bin_v) bin are merged (one kept). Also returns the
    largest frontier. Undecided when a frontier outgrows max_frontier.
    """
    ps = np.array([p0])
    vs = np.array([v0])
    biggest = 1
    for d in range(1, budget + 1):
        n = ps.size
        cp = np.empty(3 * n)
        cv = np.empty(3 * n)
        m = 0
        for k in range(n):
            for a in range(3):
                p2, v2 = _step(ps[k], vs[k], a)
                if p2 >= _P1:
                    return d, biggest
                if _lb_lookup(lb, p2, v2) <= budget - d:
                    cp[m], cv[m] = p2, v2
                    m += 1
        if m == 0:
            return budget + 1, biggest
        key = np.empty(m if bin_p > 0.0 else 0, np.int64)
        for k in range(key.size):
            key[k] = (np.int64((cp[k] - _P0) / bin_p) << 32) + np.int64((cv[k] - _V0) / bin_v)
        order = np.argsort(key) if bin_p > 0.0 else np.argsort(cp[:m])  # exact: by p, then v
        ps = np.empty(m)
        vs = np.empty(m)
        u = 0
        for t in range(m):
            o = order[t]
            if bin_p > 0.0:
                dup = t > 0 and key[o] == key[order[t - 1]]
            else:
                dup = False
                s = u - 1
                while s >= 0 and ps[s] == cp[o] and not dup:
                    dup = vs[s] == cv[o]
                    s -= 1
            if not dup:
                ps[u], vs[u] = cp[o], cv[o]
                u += 1
        ps, vs = ps[:u], vs[:u]
        biggest = max(biggest, u)
        if u > max_frontier:
            return -1, biggest
    return budget + 1, biggest


def min_steps(
    p: float,
    v: float,
    budget: int,
    lb_table: NDArray[np.uint8],
    bins: tuple[float, float] | None = None,
    max_frontier: int = MAX_FRONTIER,
) -> int:
    """Min steps from one start if ≤ budget, budget + 1 if more, -1 if undecided.

    `bins=None` merges identical states only, so the answer is exact (a proof); a (dp, dv)
    pair merges states within bins, exact only up to that merging. Any length returned is
    that of a real action sequence.
    """
    bin_p, bin_v = bins if bins is not None else (0.0, 0.0)
    return _search(p, v, budget, lb_table, bin_p, bin_v, max_frontier)[0]


def value_cascade(
    sizes: tuple[int, ...] = GRID_SIZES, tol: float = SWEEP_TOL
) -> list[NDArray[np.float64]]:
    """The value-iteration cascade: one converged table per grid size, coarse to fine."""
    tables: list[NDArray[np.float64]] = []
    values = np.zeros((2, 2))
    for n in sizes:
        values = _resample(values, n, n)
        _sweep_until(values, tol, 10_000)
        tables.append(values)
    return tables


def compute_optimum(
    sizes: tuple[int, ...] = GRID_SIZES,
    lookahead: int = LOOKAHEAD,
    lb_cells: int = LB_CELLS,
    tol: float = SWEEP_TOL,
    large_starts: int = 100_000,
    every_grid: bool = True,
) -> OptimumResult:
    """Bracket the task's optimum: the refined grid policy's average and the rigorous bound.

    `large_starts` sizes the second evaluation (the `*_100k` fields, None when 0): tests and
    the quick benchmark shrink or skip it. `every_grid` False scores only the finest grid's
    policy (`convergence` then has that one entry): the quick benchmark's. `lb_cells` 0 leaves
    `TRIVIAL_BOUND` for the caller to replace (`with_lower_bound`).
    """
    start = time.perf_counter()
    cpu = time.process_time()
    p10, v10 = evaluation.fixed_starts(10_000)
    convergence: list[tuple[int, float]] = []
    lengths = np.zeros(0, np.int64)
    tables = value_cascade(sizes, tol)
    for n, values in list(zip(sizes, tables, strict=True))[0 if every_grid else -1 :]:
        lengths = evaluation.episode_lengths(optimum_policy(values, lookahead), p10, v10)
        convergence.append((n, float(lengths.mean())))
    values = tables[-1]
    mean_100k = std_error = None
    if large_starts > 0:
        p100, v100 = evaluation.fresh_starts(FRESH_SEED, large_starts)
        lengths_100k = evaluation.episode_lengths(optimum_policy(values, lookahead), p100, v100)
        mean_100k = float(lengths_100k.mean())
        std_error = float(lengths_100k.std(ddof=1) / np.sqrt(lengths_100k.size))
    lb_table = lower_bound_table(lb_cells) if lb_cells > 0 else TRIVIAL_BOUND
    return OptimumResult(
        mean_length_10k=float(lengths.mean()),
        mean_length_100k=mean_100k,
        std_error=std_error,
        std_error_10k=float(lengths.std(ddof=1) / np.sqrt(lengths.size)),
        grid=(values.shape[0], values.shape[1]),
        convergence=convergence,
        lookahead=lookahead,
        large_starts=large_starts,
        values=values,
        lengths_10k=lengths,
        wall_s=time.perf_counter() - start,
        cpu_s=time.process_time() - cpu,
        **_lower_bound_fields(lb_table, large_starts),
    )


def lower_bound_table(cells: int = LB_CELLS) -> NDArray[np.uint8]:
    """`_cell_lower_bound` on `cells`² cells: the rigorous lower bound's table."""
    return _cell_lower_bound(cells, cells)


def cross_check(
    result: OptimumResult,
    n: int = 200,
    max_frontier: int = MAX_FRONTIER,
    bins: tuple[float, float] = DEDUP_BINS,
) -> CrossCheck:
    """Exact search on the first n of the 10k fixed starts against the policy's lengths.

    Each start asks: is there a sequence shorter than the policy's? The identical-state search
    answers rigorously when its frontier fits; otherwise the binned search answers.
    """
    start = time.perf_counter()
    p, v = evaluation.fixed_starts(10_000)
    proven = shorter = binned = undecided = 0
    gaps = np.zeros(n, np.int64)
    for k in range(n):
        length = int(result.lengths_10k[k])
        found = min_steps(p[k], v[k], length - 1, result.lb_table, None, max_frontier)
        if found == length:
            proven += 1
            continue
        if found < 0:
            found = min_steps(p[k], v[k], length - 1, result.lb_table, bins, 10 * max_frontier)
            if found == length:
                binned += 1
                continue
            if found < 0:
                undecided += 1
                continue
        shorter += 1
        gaps[k] = length - found
    return CrossCheck(
        n=n,
        proven_optimal=proven,
        shorter_found=shorter,
        binned_agrees=binned,
        undecided=undecided,
        mean_gap=float(gaps.mean()),
        max_gap=int(gaps.max()),
        wall_s=time.perf_counter() - start,
    )


def main() -> None:
    """Print the optimum and its evidence (`python -m sonqld_bench.optimum`)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check-starts", type=int, default=200)
    args = parser.parse_args()
    r = compute_optimum()
    assert None not in (r.mean_length_100k, r.std_error, r.lower_bound_100k)
    print(f"value iteration + {r.lookahead}-step lookahead, 10k fixed starts:")
    previous = None
    for n, mean in r.convergence:
        change = "" if previous is None else f"  (change {mean - previous:+.4f})"
        print(f"  {n:5d}² nodes: {mean:.4f}{change}")
        previous = mean
    print(
        f"optimum (achieved by the {r.grid[0]}² policy): 10k fixed starts "
        f"{r.mean_length_10k:.3f} ± {r.std_error_10k:.3f}, 100k starts "
        f"{r.mean_length_100k:.3f} ± {r.std_error:.3f} fresh (± = sampling standard error)"
    )
    print(
        f"rigorous lower bound ({r.lb_cells}² cells): 10k {r.lower_bound_10k:.3f}, "
        f"100k {r.lower_bound_100k:.3f}; policy at the bound on "
        f"{np.mean(r.lower_bounds_10k >= r.lengths_10k):.1%} of the 10k starts "
        f"(computed in {r.wall_s:.1f} s, {r.cpu_s:.1f} s of CPU)"
    )
    if args.check_starts > 0:
        c = cross_check(r, args.check_starts)
        print(
            f"exact search on {c.n} starts: policy proven minimal on {c.proven_optimal}, "
            f"binned search ({DEDUP_BINS[0]:g}, {DEDUP_BINS[1]:g}) agrees on {c.binned_agrees}, "
            f"shorter found on {c.shorter_found}, undecided {c.undecided}; "
            f"mean gap {c.mean_gap:.3f} steps (max {c.max_gap}) ({c.wall_s:.1f} s)"
        )


if __name__ == "__main__":
    main()

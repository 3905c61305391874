"""The paper's tabular Q-learning baseline on the mountain car (SONQL paper, section 5).

180 position bins × 150 velocity bins × 3 actions, a random initial table, ε-greedy with
ε 0.3, γ 0.95, α 0.5, 1e7 learning iterations. Episodes restart at a random start on reaching
the goal (a terminal transition: the target is the reward alone) or after 200 iterations (a
cut-off, not a terminal state: the target bootstraps). The learning loop runs in numba so that
the 1e7 iterations take well under a second; every `eval_every` iterations the greedy policy of
the current table is evaluated on fresh random-start episodes, which gives the learning curve.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from sonqld_bench import evaluation
from sonqld_bench.evaluation import Policy, car_step

POSITION_BINS = 180
"""Over the whole track [-1.2, 0.6]: 0.01 wide (the last ten bins are only ever the goal)."""
VELOCITY_BINS = 150
EPSILON = 0.3
GAMMA = 0.95
ALPHA = 0.5
INITIAL_TABLE = (-1.0, 1.0)
"""Range of the uniform random initial table: the paper only says "random"."""

_P_SCALE = POSITION_BINS / (mc.MAX_POSITION - mc.MIN_POSITION)
_V_SCALE = VELOCITY_BINS / (2.0 * mc.MAX_SPEED)
_FORCES = np.asarray(mc.ACTIONS)


@dataclass
class QLearningResult:
    """One Q-learning trial: its learning curve, final figures and the learnt table."""

    seed: int
    curve_iterations: list[int]
    curve_lengths: list[float]
    """Average greedy episode length on `eval_episodes` fresh random starts, per evaluation."""
    final_length_500: float
    """The last evaluation of the curve (the paper's own kind of figure)."""
    final_length_10k: float
    """The final table's greedy policy on `evaluation.fixed_starts(10_000)`."""
    final_length_fresh: float
    """The same on `fresh_episodes` starts of `evaluation.fresh_starts((seed, 4))` (unbiased)."""
    final_std_error_fresh: float
    learn_s: float
    """Seconds in the numba learning loop alone (excludes compilation and evaluations)."""
    learn_cpu_s: float
    """The same in CPU seconds: the honest figure when the machine is shared."""
    wall_s: float
    table: NDArray[np.float64]


@njit(cache=True)
def _bins(p: float, v: float) -> tuple[int, int]:
    """Table cell of a state; the same arithmetic as `_bins_batch`."""
    i = min(int((p - mc.MIN_POSITION) * _P_SCALE), POSITION_BINS - 1)
    j = min(int((v + mc.MAX_SPEED) * _V_SCALE), VELOCITY_BINS - 1)
    return max(i, 0), max(j, 0)


def _bins_batch(
    p: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Vectorised `_bins`, for the greedy policy evaluated outside numba."""
    i = np.clip(((p - mc.MIN_POSITION) * _P_SCALE).astype(np.int64), 0, POSITION_BINS - 1)
    j = np.clip(((v + mc.MAX_SPEED) * _V_SCALE).astype(np.int64), 0, VELOCITY_BINS - 1)
    return i, j


@njit(cache=True)
def _uniform(rng: NDArray[np.uint64]) -> float:
    """A uniform draw in [0, 1) from splitmix64 with its state in `rng[0]`.

    An explicit state (rather than numba's global generator) keeps a trial deterministic
    whatever else runs in the thread, and is about ten times faster than numba's MT19937.
    """
    rng[0] += np.uint64(0x9E3779B97F4A7C15)
    z = rng[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return np.int64(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _random_start(rng: NDArray[np.uint64]) -> tuple[float, float]:
    """The paper's start distribution (`mountain_car.random_starts`) inside numba."""
    p = mc.MIN_POSITION + (mc.GOAL_POSITION - mc.MIN_POSITION) * _uniform(rng)
    return p, -mc.MAX_SPEED + 2.0 * mc.MAX_SPEED * _uniform(rng)


@njit(cache=True)
def _argmax3(table: NDArray[np.float64], i: int, j: int) -> int:
    """First greedy action of a cell (np.argmax's tie rule), unrolled for the hot loop."""
    a = 0
    if table[i, j, 1] > table[i, j, a]:
        a = 1
    if table[i, j, 2] > table[i, j, a]:
        a = 2
    return a


@njit(cache=True)
def _learn(
    table: NDArray[np.float64],
    state: NDArray[np.float64],
    rng: NDArray[np.uint64],
    iterations: int,
) -> None:
    """Run `iterations` Q-learning steps in place; `state` = (p, v, steps in episode).

    Keeping the car's state outside lets the learning pause for an evaluation and resume the
    same episode, so the curve does not change the learning itself.
    """
    p, v, steps = state[0], state[1], int(state[2])
    i, j = _bins(p, v)
    for _ in range(iterations):
        a = int(3.0 * _uniform(rng)) if _uniform(rng) < EPSILON else _argmax3(table, i, j)
        p2, v2 = car_step(p, v, _FORCES[a])
        steps += 1
        goal = p2 >= mc.GOAL_POSITION
        i2, j2 = _bins(p2, v2)
        target = 1.0 if goal else -1.0 + GAMMA * table[i2, j2, _argmax3(table, i2, j2)]
        table[i, j, a] += ALPHA * (target - table[i, j, a])
        if goal or steps >= mc.MAX_STEPS:
            p, v = _random_start(rng)
            i, j = _bins(p, v)
            steps = 0
        else:
            p, v, i, j = p2, v2, i2, j2
    state[0], state[1], state[2] = p, v, steps


@njit(cache=True)
def table_lengths(
    table: NDArray[np.float64], position: NDArray[np.float64], velocity: NDArray[np.float64]
) -> NDArray[np.int64]:
    """Episode lengths of the table's greedy policy from each start (≤ 200): the same episodes
    as `evaluation.episode_lengths(greedy_table_policy(table), ...)`, without the numpy
    temporaries that push the table out of the cache between learning chunks."""
    lengths = np.full(position.size, mc.MAX_STEPS, np.int64)
    for k in range(position.size):
        p, v = position[k], velocity[k]
        for step in range(1, mc.MAX_STEPS + 1):
            i, j = _bins(p, v)
            p, v = car_step(p, v, _FORCES[_argmax3(table, i, j)])
            if p >= mc.GOAL_POSITION:
                lengths[k] = step
                break
    return lengths


def greedy_table_policy(table: NDArray[np.float64]) -> Policy:
    """The greedy policy of a (180, 150, 3) table, as `evaluation.episode_lengths` wants it
    (`table_lengths`' reference in the tests)."""

    def policy(p: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.int64]:
        i, j = _bins_batch(p, v)
        return np.argmax(table[i, j], axis=1)

    return policy


def run_qlearning(
    seed: int,
    iterations: int = 10_000_000,
    eval_every: int = 100_000,
    eval_episodes: int = 500,
    fresh_episodes: int = 100_000,
) -> QLearningResult:
    """One seeded, deterministic trial of the paper's tabular Q-learning baseline."""
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    table = rng.uniform(*INITIAL_TABLE, (POSITION_BINS, VELOCITY_BINS, 3))
    learn_rng = rng.integers(2**63, size=1, dtype=np.uint64)
    p0, v0 = mc.random_starts(rng, 1)
    state = np.array([p0[0], v0[0], 0.0])
    curve_iterations: list[int] = []
    curve_lengths: list[float] = []
    learn_s = learn_cpu_s = 0.0
    done = 0
    while done < iterations:
        chunk = min(eval_every, iterations - done)
        t, cpu = time.perf_counter(), time.process_time()
        _learn(table, state, learn_rng, chunk)
        learn_s += time.perf_counter() - t
        learn_cpu_s += time.process_time() - cpu
        done += chunk
        p, v = mc.random_starts(rng, eval_episodes)
        lengths = table_lengths(table, p, v)
        curve_iterations.append(done)
        curve_lengths.append(float(lengths.mean()))
    fixed = table_lengths(table, *evaluation.fixed_starts(10_000))
    fresh = table_lengths(table, *evaluation.fresh_starts((seed, 4), fresh_episodes))
    return QLearningResult(
        seed=seed,
        curve_iterations=curve_iterations,
        curve_lengths=curve_lengths,
        final_length_500=curve_lengths[-1],
        final_length_10k=float(fixed.mean()),
        final_length_fresh=float(fresh.mean()),
        final_std_error_fresh=float(fresh.std(ddof=1) / np.sqrt(fresh.size)),
        learn_s=learn_s,
        learn_cpu_s=learn_cpu_s,
        wall_s=time.perf_counter() - start,
        table=table,
    )


def main() -> None:
    """Print the baseline's figures over several seeds (`python -m sonqld_bench.qlearning`)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=10_000_000)
    parser.add_argument("--eval-every", type=int, default=100_000)
    args = parser.parse_args()
    run_qlearning(
        0, iterations=1000, eval_every=1000, fresh_episodes=10
    )  # compile (or load the cache) first
    results = [
        run_qlearning(s, iterations=args.iterations, eval_every=args.eval_every)
        for s in range(args.seeds)
    ]
    for r in results:
        print(
            f"seed {r.seed}: last 500-episode eval {r.final_length_500:6.2f}, "
            f"10k fixed starts {r.final_length_10k:6.2f}, "
            f"100k fresh starts {r.final_length_fresh:6.2f} ± {r.final_std_error_fresh:.2f}, "
            f"learning {r.learn_s:.2f} s ({r.learn_cpu_s:.2f} s CPU), wall {r.wall_s:.2f} s"
        )
    f10k = np.array([r.final_length_10k for r in results])
    f500 = np.array([r.final_length_500 for r in results])
    per_1e7 = np.mean([r.learn_s for r in results]) * 1e7 / args.iterations
    cpu_1e7 = np.mean([r.learn_cpu_s for r in results]) * 1e7 / args.iterations
    print(
        f"{len(results)} seeds, {args.iterations:.0e} iterations: "
        f"10k fixed starts {f10k.mean():.2f} ± {f10k.std(ddof=1):.2f}, "
        f"last 500-episode eval {f500.mean():.2f} ± {f500.std(ddof=1):.2f} (mean ± std); "
        f"learning {per_1e7:.2f} s ({cpu_1e7:.2f} s CPU) per 1e7 iterations"
    )


if __name__ == "__main__":
    main()

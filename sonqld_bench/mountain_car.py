"""The paper's mountain-car experiments: SONQL trials side by side, baselines, figures.

Learning phases alternate with evaluation phases: every `eval_every` SONQL iterations each
trial's greedy policy runs 500 random-start episodes and the average episode length is
recorded. After learning, each final policy is scored on 100,000 starts drawn afresh from the
start distribution with the trial's own seed (`evaluation.fresh_starts`): the headline, an
unbiased estimate of its expected episode length. It is also run on the 10,000 fixed starts
every method shares (`evaluation.fixed_starts`), for paired differences only: that set is
easier than the distribution (the optimum: 48.88 on it, 49.2 in expectation).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import chain
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from schemas import Weights, encode
from sonqld.core import SONQLConfig, epsilon_greedy
from sonqld.core.network import select
from sonqld_bench import forkserver
from sonqld_bench.evaluation import (
    car_steps,
    episode_lengths,
    fixed_starts,
    fresh_starts,
    greedy_lengths,
)

Progress = Callable[[int], None]
"""Called with the number of SONQL iterations just completed (for a progress bar)."""

MOUNTAIN_CAR = SONQLConfig(
    state_low=(mc.MIN_POSITION, -mc.MAX_SPEED),
    state_high=(mc.MAX_POSITION, mc.MAX_SPEED),
    action_low=-1.0,
    action_high=1.0,
    n_actions=3,
    hidden=(15, 15),
    gamma=0.975,
    value_scale=0.5,
    epsilon=0.3,
    density=0.075,
    learning_rate=6e-4,
    averaging=0.999,
    td_clip=0.3,
    weight_decay=4e-5,
)
"""The paper's SONQL network, ε and database for the mountain car (τ 0.075 gives ≈470 samples
at 20k iterations), in batch mode with α 6e-4, the greedy policy on weights averaged over the
last ≈1000 iterations (it damps the late chatter of the greedy policy) and TD errors clipped to
±0.3 in the gradient (the Huber loss: it stops the late collapses of about one trial in a
hundred). γ 0.975, not the paper's 0.95: every γ gives the same optimal (minimum-time) policy,
but with a longer horizon a step saved far from the goal is worth more, so the learnt Q orders
the actions there better. The network fits 0.5·Q, as large as 0.95's Q. The hidden layers
shrink by 4e-5 an iteration (`weight_decay`): without it a trial in a hundred drifts late, its
weights growing, to a policy above 55 steps. See docs/results.md."""

DATABASE_DENSITIES = {"d470": 0.075, "d280": 0.096, "d150": 0.132, "d85": 0.169, "d1": 10.0}
"""τ for each database size of the paper's ablation (d1: every sample evicts all others),
calibrated on 5 trials at each run's length (the database keeps growing slowly with
iterations): 276, 149 and 81 samples at τ 0.0965, 0.1324, 0.1737, then scaled by size ∝ τ^−2.1."""


FRESH_STREAM = 4
"""The seed sequence's second word for the final scoring's fresh starts (learning uses 1, the
forward and random policies 2)."""


@dataclass
class SonqlRun:
    """Everything one batch of SONQL trials produced."""

    density: float
    iterations: list[int] = field(default_factory=list)
    updates: list[float] = field(default_factory=list)
    """Mean network updates (samples back-propagated) per trial at each evaluation."""
    lengths: list[list[float]] = field(default_factory=list)
    """Per evaluation, per trial: the 500-episode average length."""
    db_sizes: list[list[int]] = field(default_factory=list)
    final_10k: list[float] = field(default_factory=list)
    """Per trial: the final policy's average on `evaluation.fixed_starts(10_000)`."""
    final_fresh: list[float] = field(default_factory=list)
    """Per trial: the final policy's average on its own fresh starts (the headline)."""
    final_fresh_se: list[float] = field(default_factory=list)
    """Per trial: the standard error of `final_fresh` (episode lengths' std / √n)."""
    fresh_episodes: int = 0
    wall_s: float = 0.0
    eval_s: float = 0.0
    """Seconds in the 500-episode evaluation phases and the fixed-set run (summed over workers)."""
    score_s: float = 0.0
    """Seconds scoring the final policies on the fresh starts (summed over workers)."""
    layers: list[tuple[NDArray[np.float32], NDArray[np.float32]]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The figures of results.json: `mean`, `std_error` (of the mean over trials), `std`
        (over trials), `worst`, `trials_above_*` and `per_trial` all on the fresh starts;
        `fixed_10k` for paired differences between methods."""
        final_500 = np.asarray(self.lengths[-1])
        final_10k = np.asarray(self.final_10k)
        fresh = np.asarray(self.final_fresh)
        curve = np.asarray(self.lengths)
        n = fresh.size
        return {
            "density": self.density,
            "mean": float(fresh.mean()),
            "std_error": float(fresh.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
            "std": float(fresh.std()),
            "median": float(np.median(fresh)),
            "worst": float(fresh.max()),
            "per_trial": fresh.round(3).tolist(),
            "per_trial_std_error": np.asarray(self.final_fresh_se).round(4).tolist(),
            "fresh_episodes": self.fresh_episodes,
            "trials_above_55": int((fresh > 55).sum()),
            "trials_above_60": int((fresh > 60).sum()),
            "fixed_10k": {
                "mean": float(final_10k.mean()),
                "std": float(final_10k.std()),
                "worst": float(final_10k.max()),
                "per_trial": final_10k.round(3).tolist(),
            },
            "mean_500": float(final_500.mean()),
            "std_500": float(final_500.std()),
            "per_trial_500": final_500.round(3).tolist(),
            "curve": {
                "iterations": self.iterations,
                "updates": self.updates,
                "mean": curve.mean(axis=1).round(3).tolist(),
                "std": curve.std(axis=1).round(3).tolist(),
            },
            "db_size": {
                "final": self.db_sizes[-1],
                "mean_curve": np.asarray(self.db_sizes).mean(axis=1).round(1).tolist(),
            },
            "wall_s": round(self.wall_s, 2),
            "eval_s": round(self.eval_s, 2),
            "score_s": round(self.score_s, 2),
        }


def train_sonql(
    config: SONQLConfig,
    n_trials: int,
    iterations: int,
    seed: int,
    eval_every: int,
    eval_episodes: int = 500,
    final_episodes: int = 10_000,
    progress: Progress | None = None,
    fresh_episodes: int = 100_000,
) -> SonqlRun:
    """Run `n_trials` independent SONQL learners on the mountain car, side by side.

    Trial i's final policy is scored on `fresh_episodes` starts of
    `fresh_starts((seed, FRESH_STREAM, i))`: seeded, and apart from every stream learning draws.
    """
    from sonqld.core.sonql import SONQL  # torch: in the workers only (`start_workers`)

    start = time.perf_counter()
    agent = SONQL(config, n_nets=n_trials, seed=seed)
    rng = np.random.default_rng([seed, 1])
    actions = config.actions()
    state = np.stack(mc.random_starts(rng, n_trials), axis=1)  # [p, v] per trial
    steps = np.zeros(n_trials, np.int64)
    run = SonqlRun(density=config.density)
    for it in range(1, iterations + 1):
        q = agent.q_values(config.scale_state(state))
        choice = epsilon_greedy(q, config.epsilon, rng)
        next_state, goal = car_steps(state, actions[choice])
        agent.observe(state, actions[choice], mc.reward(goal), next_state, goal)
        agent.learn()
        steps += 1
        restart = goal | (steps >= mc.MAX_STEPS)
        if restart.any():
            next_state[restart, 0], next_state[restart, 1] = mc.random_starts(
                rng, int(restart.sum())
            )
            steps[restart] = 0
        state = next_state
        if it % eval_every == 0 or it == iterations:
            t_eval = time.perf_counter()
            sp, sv = mc.random_starts(rng, n_trials * eval_episodes)
            lengths = greedy_lengths(
                agent.greedy_layers(),
                config,
                sp.reshape(n_trials, -1),
                sv.reshape(n_trials, -1),
            )
            run.iterations.append(it)
            run.updates.append(float(agent.updates.mean()))
            run.lengths.append(lengths.mean(axis=1).tolist())
            run.db_sizes.append(agent.db.sizes().tolist())
            run.eval_s += time.perf_counter() - t_eval
        if progress is not None:
            progress(1)
    run.layers = agent.greedy_layers()
    t_eval = time.perf_counter()
    fp, fv = fixed_starts(final_episodes)
    final = greedy_lengths(
        run.layers, config, np.tile(fp, (n_trials, 1)), np.tile(fv, (n_trials, 1))
    )
    run.final_10k = final.mean(axis=1).tolist()
    run.eval_s += time.perf_counter() - t_eval
    t_score = time.perf_counter()
    run.fresh_episodes = fresh_episodes
    for trial in range(n_trials):
        sp, sv = fresh_starts((seed, FRESH_STREAM, trial), fresh_episodes)
        one = [(w[trial : trial + 1], b[trial : trial + 1]) for w, b in run.layers]
        lengths = greedy_lengths(one, config, sp[None], sv[None])
        run.final_fresh.append(float(lengths.mean()))
        run.final_fresh_se.append(float(lengths.std(ddof=1) / np.sqrt(fresh_episodes)))
    run.score_s = time.perf_counter() - t_score
    run.wall_s = time.perf_counter() - start
    return run


def chunk_sizes(n_trials: int) -> list[int]:
    """Trials per worker task: 25 (5 for small runs, so two cores share them).

    Chunks of 50 were no faster (torch's step: 266 s for 100 × 20,000 iterations against 259 s;
    the compiled step's cost is per trial); kept at 25, so that the documented per-trial
    results stay reproducible (the results depend on the chunking, see docs/results.md).

    Results depend on the chunking, which depends only on `n_trials`, never on `workers`.
    """
    chunk = 5 if n_trials <= 20 else 25
    return [min(chunk, n_trials - i) for i in range(0, n_trials, chunk)]


_progress_counter: Synchronized[int] | None = None


def _init_worker(counter: Synchronized[int]) -> None:
    import torch

    global _progress_counter
    _progress_counter = counter
    torch.set_num_threads(1)
    numba.set_num_threads(1)


def _count(k: int) -> None:
    assert _progress_counter is not None
    with _progress_counter.get_lock():
        _progress_counter.value += k


def _train_chunk(args: tuple[SONQLConfig, int, int, int, int, int]) -> SonqlRun:
    config, n_trials, iterations, seed, eval_every, fresh = args
    return train_sonql(
        config, n_trials, iterations, seed, eval_every, progress=_count, fresh_episodes=fresh
    )


@dataclass
class Workers:
    """Worker processes (one thread each, forked from `forkserver`'s server, which has torch
    and numba loaded) with the progress counter they share: a benchmark starts them once for
    all its phases. The main process, which only schedules, imports no torch."""

    pool: ProcessPoolExecutor
    counter: Synchronized[int]


@contextmanager
def start_workers(n: int) -> Iterator[Workers]:
    """`n` workers, shut down without waiting for them to exit (≈ 1 s each, torch's
    teardown), which they do meanwhile."""
    context = forkserver.context()
    counter = context.Value("q", 0)
    pool = ProcessPoolExecutor(
        max_workers=n, mp_context=context, initializer=_init_worker, initargs=(counter,)
    )
    try:
        yield Workers(pool, counter)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def train_sonql_parallel(
    config: SONQLConfig,
    n_trials: int,
    iterations: int,
    seed: int,
    eval_every: int,
    workers: int | Workers = 2,
    progress: Progress | None = None,
    fresh_episodes: int = 100_000,
) -> SonqlRun:
    """`train_sonql` over chunks of trials in worker processes: `workers` of them started for
    this call (one per core), or those given."""
    start = time.perf_counter()
    sizes = chunk_sizes(n_trials)
    tasks = [
        (config, n, iterations, seed + 7919 * i, eval_every, fresh_episodes)
        for i, n in enumerate(sizes)
    ]
    if isinstance(workers, int):
        with start_workers(min(workers, len(tasks))) as own:
            return train_sonql_parallel(
                config, n_trials, iterations, seed, eval_every, own, progress, fresh_episodes
            )
    workers.counter.value = 0
    futures = [workers.pool.submit(_train_chunk, task) for task in tasks]
    reported = 0
    while not all(f.done() for f in futures):
        wait(futures, timeout=0.5)
        if progress is not None:
            done = workers.counter.value // len(tasks)
            progress(done - reported)
            reported = done
    runs = [f.result() for f in futures]
    merged = SonqlRun(density=config.density, iterations=runs[0].iterations)
    weights = np.asarray(sizes, float) / n_trials
    merged.updates = (np.asarray([r.updates for r in runs]).T @ weights).tolist()
    evaluations = range(len(merged.iterations))
    merged.lengths = [list(chain.from_iterable(r.lengths[k] for r in runs)) for k in evaluations]
    merged.db_sizes = [list(chain.from_iterable(r.db_sizes[k] for r in runs)) for k in evaluations]
    merged.final_10k = list(chain.from_iterable(r.final_10k for r in runs))
    merged.final_fresh = list(chain.from_iterable(r.final_fresh for r in runs))
    merged.final_fresh_se = list(chain.from_iterable(r.final_fresh_se for r in runs))
    merged.fresh_episodes = runs[0].fresh_episodes
    merged.eval_s = sum(r.eval_s for r in runs)
    merged.score_s = sum(r.score_s for r in runs)
    merged.layers = [
        (
            np.concatenate([r.layers[i][0] for r in runs]),
            np.concatenate([r.layers[i][1] for r in runs]),
        )
        for i in range(len(runs[0].layers))
    ]
    merged.wall_s = time.perf_counter() - start
    return merged


def fixed_policy_lengths(
    policy: Callable[[np.random.Generator, int], NDArray[np.int64]],
    n_trials: int,
    seed: int,
    episodes: int = 10_000,
    fresh: bool = False,
) -> list[float]:
    """Per trial, the average length of a policy that ignores the state (forward, random):
    on `fixed_starts(episodes)`, or with `fresh` on each trial's own fresh starts."""
    rng = np.random.default_rng([seed, 2])
    lengths = []
    for trial in range(n_trials):
        p, v = (
            fresh_starts((seed, FRESH_STREAM, trial), episodes) if fresh else fixed_starts(episodes)
        )
        lengths.append(float(episode_lengths(lambda pp, _vv: policy(rng, pp.size), p, v).mean()))
    return lengths


def std_error(values: NDArray[np.float64]) -> float:
    """The standard error of the mean over trials (NaN for one trial)."""
    return float(values.std(ddof=1) / np.sqrt(values.size)) if values.size > 1 else math.nan


def forward_policy(_rng: np.random.Generator, n: int) -> NDArray[np.int64]:
    """Full throttle forward, whatever the state."""
    return np.full(n, 2)


def random_policy(rng: np.random.Generator, n: int) -> NDArray[np.int64]:
    """A uniformly random force each step."""
    return rng.integers(0, 3, n)


def fixed_policy_summary(
    policy: Callable[[np.random.Generator, int], NDArray[np.int64]],
    n_trials: int,
    seed: int,
    fresh_episodes: int,
) -> dict[str, Any]:
    """The benchmark's row for a policy that ignores the state: `fresh_episodes` fresh starts
    split over `n_trials` trials (mean, its standard error over them), and one run of the 10k
    fixed set (paired differences need its mean; the forward policy's runs are all alike)."""
    lengths = np.array(
        fixed_policy_lengths(policy, n_trials, seed, fresh_episodes // n_trials, fresh=True)
    )
    (fixed,) = fixed_policy_lengths(policy, 1, seed)
    return {
        "mean": float(lengths.mean()),
        "std_error": std_error(lengths),
        "std": float(lengths.std()),
        "per_trial": lengths.round(3).tolist(),
        "fixed_10k": {"mean": fixed},
    }


def save_weights(run: SonqlRun, directory: Path, name: str) -> list[str]:
    """Each trial's final weights, in the format the learner publishes (schemas.Weights)."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for trial in range(len(run.final_10k)):
        layers = select(run.layers, trial)
        message = Weights.from_arrays(
            layers,
            version=1,
            stamp=0.0,
            samples_seen=run.iterations[-1],
            db_size=int(run.db_sizes[-1][trial]),
        )
        path = directory / f"{name}_trial{trial:03d}.msgpack"
        path.write_bytes(encode(message))
        paths.append(str(path.relative_to(directory.parent)))
    return paths


def write_results(out: Path, results: dict[str, object]) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(json.dumps(results, indent=1))
    return path


def config_dict(config: SONQLConfig) -> dict[str, object]:
    return json.loads(config.model_dump_json())


__all__ = [
    "DATABASE_DENSITIES",
    "MOUNTAIN_CAR",
    "SonqlRun",
    "config_dict",
    "fixed_policy_lengths",
    "fixed_policy_summary",
    "forward_policy",
    "random_policy",
    "save_weights",
    "start_workers",
    "std_error",
    "train_sonql",
    "train_sonql_parallel",
    "write_results",
]

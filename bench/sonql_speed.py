"""Speed of the SONQL core: learning iterations for 100 mountain-car trials side by side,
in both update modes (the batch one compiled and in torch), and the cost of a database insert
at thousands of samples.

    .venv/bin/python bench/sonql_speed.py [--trials 100] [--threads 1]

Prints medians over repeated runs (2 shared cores: absolute numbers move with the load, the
ratios between rows measured in one run are what to compare).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from sonqld.core import SONQLConfig
from sonqld.core.database import SampleDatabase
from sonqld.core.sonql import SONQL
from sonqld_bench.mountain_car import MOUNTAIN_CAR


def filled_learner(
    config: SONQLConfig, trials: int, size: int, compiled: bool | None = None
) -> SONQL:
    """A learner whose databases hold exactly `size` random samples each."""
    agent = SONQL(
        config.model_copy(update={"density": 1e-9}), n_nets=trials, seed=0, compiled=compiled
    )
    rng = np.random.default_rng(0)
    for _ in range(size):
        s = rng.uniform(-1, 1, (trials, 2)) * [1.2, 0.07]
        agent.observe(
            s, rng.choice(config.actions(), trials), -np.ones(trials), s, np.zeros(trials, bool)
        )
    return agent


def median_ms(fn: object, repeats: int) -> float:
    assert callable(fn)
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.trials} trials")
    for size in (150, 470):
        for compiled in (True, False):
            batch = filled_learner(MOUNTAIN_CAR, args.trials, size, compiled)
            ms = median_ms(batch.learn, 30)
            print(
                f"batch ({'compiled' if compiled else 'torch   '}) D={size:4d}: {ms:7.2f} ms per "
                f"iteration → 20,000 iterations ≈ {ms * 20:.0f} s"
            )
    seq = filled_learner(MOUNTAIN_CAR.model_copy(update={"update": "sequential"}), args.trials, 470)
    ms = median_ms(seq.learn, 3)
    print(
        f"sequential          D= 470: {ms:7.2f} ms per iteration "
        f"→ 20,000 iterations ≈ {ms * 20:.0f} s"
    )
    rng = np.random.default_rng(1)
    for size in (1000, 5000):
        db = SampleDatabase(1, state_dim=2, density=1e-9)
        keys = rng.uniform(-1, 1, (size + 200, 4)).astype(np.float32)
        for k in keys[:size]:
            db.insert(
                k[None, :2], k[None, 2], k[None, 3], k[None, 3], k[None, :2], np.zeros(1, bool)
            )
        t = time.perf_counter()
        for k in keys[size:]:
            db.insert(
                k[None, :2], k[None, 2], k[None, 3], k[None, 3], k[None, :2], np.zeros(1, bool)
            )
        us = (time.perf_counter() - t) / 200 * 1e6
        print(f"database insert at {size} samples: {us:.1f} µs")


if __name__ == "__main__":
    main()

"""Time the numba tabular Q-learning: seconds per 1e7 learning iterations, and per trial.

Usage: .venv/bin/python bench/qlearning_speed.py [--repeats N]
The first call compiles (or loads numba's on-disk cache) and is timed separately; the learning
figure excludes the evaluation phases, the trial figure includes them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sonqld_bench import qlearning


def main() -> None:
    """Print compile time, learning time per 1e7 iterations and the whole-trial wall time."""
    parser = argparse.ArgumentParser(description="numba tabular Q-learning speed")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    t = time.perf_counter()
    qlearning.run_qlearning(0, iterations=1000, eval_every=1000, eval_episodes=10)
    print(f"first call (compile or cache load): {time.perf_counter() - t:.2f} s")
    learn, cpu, wall = [], [], []
    for seed in range(args.repeats):
        r = qlearning.run_qlearning(seed)
        learn.append(r.learn_s)
        cpu.append(r.learn_cpu_s)
        wall.append(r.wall_s)
        print(
            f"seed {seed}: learning {r.learn_s:.3f} s ({r.learn_cpu_s:.3f} s CPU) "
            f"per 1e7 iterations, trial {r.wall_s:.2f} s"
        )
    print(
        f"learning {np.mean(learn):.3f} s (min {np.min(learn):.3f}; "
        f"{np.mean(cpu):.3f} s CPU) per 1e7 iterations; "
        f"whole trial with 100 evaluations of 500 episodes and the 10k final one "
        f"{np.mean(wall):.2f} s"
    )


if __name__ == "__main__":
    main()

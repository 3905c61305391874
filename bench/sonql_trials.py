"""The speed target of the mountain-car benchmark: 100 SONQL trials × 20,000 iterations (D≈470),
with the benchmark's evaluation phases, timed; and the figures the target asks of them.

    .venv/bin/python bench/sonql_trials.py [--trials 100] [--iterations 20000] [--seed 0]
        [--override '{"td_clip": null, "learning_rate": 8e-4}']

Runs `sonql_d470` of `sonqld bench mountain-car` alone (the same call, so the same per-trial
results for the same seed) and prints its wall time, the headline (each trial's final policy on
its own 100,000 fresh starts: mean ± standard error over trials, std, median, worst, trials
above 55 and 60) and the same figures on the 10k fixed starts (for paired differences).
`--override` changes fields of the benchmark's
`SONQLConfig` (the variants docs/results.md compares).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sonqld.core import SONQLConfig
from sonqld_bench.mountain_car import MOUNTAIN_CAR, train_sonql_parallel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--override", type=json.loads, default={}, help="JSON: config fields")
    parser.add_argument(
        "--json", type=Path, help="write the run's summary (per-trial figures) here"
    )
    args = parser.parse_args()
    config = SONQLConfig.model_validate(MOUNTAIN_CAR.model_dump() | args.override)
    start = time.perf_counter()
    run = train_sonql_parallel(
        config, args.trials, args.iterations, args.seed, eval_every=args.iterations // 20
    )
    wall = time.perf_counter() - start
    print(
        f"{args.trials} trials x {args.iterations} iterations, seed {args.seed}"
        f"{' ' + json.dumps(args.override) if args.override else ''}: {wall:.1f} s wall; "
        f"in the workers {run.eval_s:.1f} s evaluation phases (500-episode and 10k fixed), "
        f"{run.score_s:.1f} s scoring on the fresh starts"
    )
    s = run.summary()
    if args.json is not None:
        s |= {"wall_s": round(wall, 1), "seed": args.seed, "override": args.override}
        args.json.write_text(json.dumps(s, indent=1))
    print(
        f"fresh starts ({s['fresh_episodes']} a trial): {s['mean']:.2f} ± {s['std_error']:.2f} "
        f"(standard error), std {s['std']:.2f}, median {s['median']:.2f}, worst {s['worst']:.1f}, "
        f"above 55: {s['trials_above_55']}, above 60: {s['trials_above_60']}"
    )
    final = np.asarray(run.final_10k)
    print(
        f"10k fixed starts: {final.mean():.2f} ± {final.std():.2f} (std), "
        f"median {np.median(final):.2f}, worst {final.max():.1f}; "
        f"last 500-episode evaluation {np.mean(run.lengths[-1]):.2f}"
    )


if __name__ == "__main__":
    main()

"""`sonqld bench mountain-car`: every method of the paper's table, one results.json, figures."""

from __future__ import annotations

import time
from concurrent.futures import Future, as_completed
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from sonqld_bench import mountain_car as bench
from sonqld_bench.figures import plot_learning_curves
from sonqld_bench.optimum import GRID_SIZES, LB_CELLS, compute_optimum, lower_bound_table
from sonqld_bench.qlearning import run_qlearning

UPDATE_BUDGET = 8_000_000
"""Network updates per trial in the database ablation (the paper's Fig. 5 x-range)."""
D1_ITERATIONS = 40_000
"""D = 1 would need 8e6 iterations for the same budget (hours): 40,000 show it not learning."""
QUICK_ITERATIONS = 12_000
"""The quick run's SONQL iterations: the 100-trial curve is within about a step of its end
from there (51.8 at 12,000, 50.5 at 20,000 on 500-episode evaluations,
docs/results-data/mountain-car.json)."""
QUICK_GRID_SIZES = GRID_SIZES[:-1]
"""The quick run's optimum stops at the 801² grid (its 10k-start average equals the 1601²
one's to three decimals, 48.880), scores only that grid's policy and skips the 100k-start
evaluation: 5 s instead of 50."""
FRESH_EPISODES = 100_000
"""Fresh starts per trial for the headline scores (`mountain_car.train_sonql`'s default)."""
QUICK_FRESH_EPISODES = 10_000
"""The quick run scores each final SONQL policy on this many fresh starts: still unbiased; the
per-trial scoring error (≈ 0.3 steps, 0.1 at 100,000) is small beside the spread over trials
(≈ 2) and is part of the standard error reported, which is taken over the trials' scores."""


def run_mountain_car(
    out: Path,
    trials: int = 100,
    quick: bool = False,
    seed: int = 0,
    update: str = "batch",
    workers: int = 2,
) -> dict[str, Any]:
    """Run the benchmark, write `out/results.json`, the weights and the figures."""
    start = time.perf_counter()
    config = bench.MOUNTAIN_CAR.model_copy(update={"update": update})
    iterations = QUICK_ITERATIONS if quick else 20_000
    ablation = (
        {}
        if quick
        else {name: tau for name, tau in bench.DATABASE_DENSITIES.items() if name != "d470"}
    )
    q_trials = min(trials, 2 if quick else 20)
    results: dict[str, Any] = {
        "command": f"sonqld bench mountain-car --trials {trials}"
        + (" --quick" if quick else "")
        + f" --seed {seed} --update {update}",
        "config": bench.config_dict(config),
        "trials": trials,
        "methods": {},
    }
    methods: dict[str, Any] = results["methods"]
    plan = {"sonql_d470": iterations}
    for name in ablation:
        plan[f"sonql_{name}"] = D1_ITERATIONS if name == "d1" else UPDATE_BUDGET // int(name[1:])
    columns = (
        TextColumn("{task.description:<14}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    # the workers start once for every phase: each imports torch and numba
    with Progress(*columns) as progress, bench.start_workers(workers) as pool:
        for i, (name, its) in enumerate(plan.items()):
            task = progress.add_task(name, total=its)
            cfg = config.model_copy(update={"density": bench.DATABASE_DENSITIES[name[6:]]})
            run = bench.train_sonql_parallel(
                cfg,
                n_trials=trials,
                iterations=its,
                seed=seed + 1000 * i,
                eval_every=max(its // (10 if quick else 20), 1),
                workers=pool,
                progress=partial(progress.advance, task),
                fresh_episodes=QUICK_FRESH_EPISODES if quick else FRESH_EPISODES,
            )
            summary = run.summary()
            summary["weights"] = bench.save_weights(run, out / "weights", name)
            methods[name] = summary
        # Single-threaded tasks (the optimum's two halves, the Q-learning trials, the fixed
        # policies), shared by the workers as they come free.
        q_task = progress.add_task("qlearning", total=q_trials)
        o_task = progress.add_task("optimum", total=2)
        bound_future = pool.pool.submit(lower_bound_table, LB_CELLS)
        optimum_future = pool.pool.submit(
            compute_optimum,
            sizes=QUICK_GRID_SIZES if quick else GRID_SIZES,
            large_starts=0 if quick else 100_000,
            every_grid=not quick,
            lb_cells=0,
        )
        q_futures: list[Future[Any]] = [
            pool.pool.submit(run_qlearning, seed + t) for t in range(q_trials)
        ]
        fixed_futures = {
            name: pool.pool.submit(
                bench.fixed_policy_summary, policy, min(trials, 10), seed, FRESH_EPISODES
            )
            for name, policy in (("forward", bench.forward_policy), ("random", bench.random_policy))
        }
        optimum_futures: list[Future[Any]] = [optimum_future, bound_future]
        for future in as_completed([*optimum_futures, *q_futures]):
            progress.advance(o_task if future in optimum_futures else q_task)
        q_runs = [f.result() for f in q_futures]
        optimum = optimum_future.result().with_lower_bound(bound_future.result())
    q_10k = np.array([r.final_length_10k for r in q_runs])
    q_fresh = np.array([r.final_length_fresh for r in q_runs])
    methods["qlearning"] = {
        "mean": float(q_fresh.mean()),
        "std_error": bench.std_error(q_fresh),
        "std": float(q_fresh.std()),
        "worst": float(q_fresh.max()),
        "per_trial": q_fresh.round(3).tolist(),
        "per_trial_std_error": [round(r.final_std_error_fresh, 4) for r in q_runs],
        "fixed_10k": {
            "mean": float(q_10k.mean()),
            "std": float(q_10k.std()),
            "per_trial": q_10k.round(3).tolist(),
        },
        "per_trial_500": [round(r.final_length_500, 3) for r in q_runs],
        "iterations": q_runs[0].curve_iterations[-1],
        "curve": {
            "iterations": q_runs[0].curve_iterations,
            "mean": np.mean([r.curve_lengths for r in q_runs], axis=0).round(3).tolist(),
        },
        "learn_s_per_trial": float(np.mean([r.learn_s for r in q_runs])),
        "wall_s": float(sum(r.wall_s for r in q_runs)),
    }
    methods |= {name: f.result() for name, f in fixed_futures.items()}
    fresh_optimum = optimum.mean_length_100k is not None
    methods["optimum"] = {
        # the fresh 100k figure where computed (the full run), else the fixed set's (--quick)
        "mean": optimum.mean_length_100k if fresh_optimum else optimum.mean_length_10k,
        "std_error": optimum.std_error if fresh_optimum else optimum.std_error_10k,
        "measure": "fresh_100k" if fresh_optimum else "fixed_10k",
        "fixed_10k": {"mean": optimum.mean_length_10k},
        "mean_100k": optimum.mean_length_100k,
        "std_error_100k": optimum.std_error,
        "lower_bound": optimum.lower_bound_10k,
        "lower_bound_100k": optimum.lower_bound_100k,
        "convergence": optimum.convergence,
        "wall_s": optimum.wall_s,
    }
    results["wall_s"] = round(time.perf_counter() - start, 1)
    bench.write_results(out, results)
    results["figures"] = [str(p) for p in plot_learning_curves(results, out)]
    bench.write_results(out, results)
    return results


def table(results: dict[str, Any]) -> str:
    """The paper's table, ours beside it, as plain text for the terminal."""
    fresh = results["methods"]["sonql_d470"].get("fresh_episodes", FRESH_EPISODES)
    paper = {
        "forward": "86",
        "random": "110",
        "qlearning": "50 ± 1.3",
        "sonql_d470": "53 ± 2.1",
        "sonql_d280": "54",
        "sonql_d150": "56",
        "sonql_d85": "58",
        "sonql_d1": "no convergence",
        "optimum": "-",
    }
    lines = [
        "ours: mean ± standard error over trials, each trial's final policy on its own fresh "
        f"starts (SONQL {fresh // 1000}k, Q-learning 100k, forward and random 100k split over "
        "the trials; the optimum under --quick: the 10k fixed set); std over trials; "
        "fixed: the 10k fixed starts (for paired differences only)",
        f"{'method':<12} {'paper':>16} {'ours (fresh)':>16} {'std':>6} {'worst':>6} "
        f"{'fixed 10k':>9} {'last 500':>15}",
    ]
    for name, m in results["methods"].items():
        ours = f"{m['mean']:.2f} ± {m.get('std_error') or 0.0:.2f}"
        std = f"{m['std']:.2f}" if "std" in m else ""
        worst = f"{m['worst']:.1f}" if "worst" in m else ""
        fixed = f"{m['fixed_10k']['mean']:.2f}" if "fixed_10k" in m else ""
        last = f"{m['mean_500']:.2f} ± {m['std_500']:.2f}" if "mean_500" in m else ""
        lines.append(
            f"{name:<12} {paper.get(name, '-'):>16} {ours:>16} {std:>6} {worst:>6} "
            f"{fixed:>9} {last:>15}"
        )
    lines.append(f"wall time {results['wall_s']:.0f} s")
    return "\n".join(lines)

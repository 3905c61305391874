"""What shared learning buys a URIS fleet: simulated time until the greedy policy reaches 90 %
of PD, per robot against pooled, for fleets of N robots.

For every seed and N: the fleet learns in deterministic lock-step in-process
(`sonqld.episode.learn_fleet`, what `sonqld demo --robots N --lock-step K [--shared]` does over
Zenoh, K the config's sweeps per sample), robot i with its own tank, target motion and
exploration (`sonqld.fleet.robot_seed`). Every `--every` ticks robot 0's greedy policy (its
own network, or the pool's) acts for 400 samples on robot 0's target motion, against PD on
the same motion. The time to 90 % is the first check from which every later check stays at
or above 90 % of PD (censored at the run's end: reported as None). Per-robot learning does
not depend on N (each robot learns from its own samples alone), so it is run once, at the
largest N: robot 0's time is the per-robot figure, and the time until all of the first N
robots have reached 90 % is the fleet's.

    .venv/bin/python bench/fleet_learning.py --seeds 300-309 \
        --out docs/results-data/fleet-learning.json
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import torch

from plant_sim.uris.config import UrisConfig
from plant_sim.uris.node import UrisPlant
from plant_sim.uris.pd import evaluate as evaluate_pd
from sonqld import episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, load
from sonqld.control import check_weights
from sonqld.fleet import robot_config, robot_names, robot_seed
from sonqld_bench.reaching import first_time_to_stay, time_summary

EVAL_SAMPLES = 400


def seeds_arg(text: str) -> list[int]:
    """`300-309` or `300,305`."""
    if "-" in text:
        first, last = map(int, text.split("-"))
        return list(range(first, last + 1))
    return [int(s) for s in text.split(",")]


def trial(
    config: str, dof: str, seed: int, n: int, pooled: bool, ticks: int, every: int
) -> dict[str, Any]:
    """One fleet of `n` robots: per checked robot, the ratio to PD at every check."""
    torch.set_num_threads(1)
    base = load(Path(config), {"daemon": {"seed": seed}, "learner": {"seed": seed}})
    names = robot_names(base.robot, n)
    cfgs = [robot_config(base, name, i) for i, name in enumerate(names)]
    seeds = [robot_seed(seed, i) for i in range(n)]
    checked = [0] if pooled else list(range(n))  # a pool's policy is robot 0's
    pd = {i: evaluate_pd(UrisConfig(), seeds[i], EVAL_SAMPLES)[dof] for i in checked}
    ratios: dict[int, list[float]] = {i: [] for i in checked}
    at: list[int] = []

    def check(tick: int, learners: list[episode.Learners]) -> None:
        if (tick + 1) % every:
            return
        at.append(tick + 1)
        for i in checked:
            ln = learners[i][dof]
            layers = {dof: check_weights(ln.weights(), ln.sonql.config)}
            greedy = episode.evaluate(cfgs[i], UrisPlant(), seeds[i], EVAL_SAMPLES, layers)
            ratios[i].append(greedy[dof] / pd[i])

    sweeps = base.learner.sweeps_per_sample or 3
    plants = [UrisPlant() for _ in range(n)]
    start = time.perf_counter()
    runs = episode.learn_fleet(cfgs, plants, seeds, ticks, sweeps, pooled=pooled, after_tick=check)
    return {
        "seed": seed,
        "robots": n,
        "pooled": pooled,
        "ticks_checked": at,
        "ratios": {str(i): r for i, r in ratios.items()},
        "time_to_90": {str(i): first_time_to_stay(at, r) for i, r in ratios.items()},
        "db_size": runs[0].db_size[dof],
        "wall_seconds": time.perf_counter() - start,
    }


def figure(result: dict[str, Any], path: Path) -> None:
    """Time to 90 % of PD against the fleet's size: medians and quartiles, per robot and
    pooled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = [int(n) for n in result["table"]]
    dt = result["sample_time"]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for key, label, shift in (
        ("per_robot", "per robot (each robot's own network)", -0.04),
        ("pooled", "pooled (one network for the fleet)", 0.04),
    ):
        rows = [result["table"][str(n)][key] for n in sizes]
        med = [r["median_ticks"] * dt for r in rows]
        low = [m - r["quartiles"][0] * dt for m, r in zip(med, rows, strict=True)]
        high = [r["quartiles"][1] * dt - m for m, r in zip(med, rows, strict=True)]
        xs = [n * (1 + shift) for n in sizes]
        ax.errorbar(xs, med, yerr=[low, high], marker="o", capsize=3, label=label)
    ax.set_xscale("log", base=2)
    ax.set_xticks(sizes, [str(n) for n in sizes])
    ax.set_xlabel("robots in the fleet")
    ax.set_ylabel("simulated s until ≥ 90 % of PD")
    ax.set_title(f"URIS {result['dof']}, {len(result['seeds'])} seeds: median and quartiles")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dof", default="yaw", choices=["yaw", "x"])
    parser.add_argument("--config", type=Path, help="default deploy/config/uris-DOF.toml")
    parser.add_argument("--seeds", type=seeds_arg, default=seeds_arg("300-309"))
    parser.add_argument("--robots", default="1,2,4,8", help="fleet sizes (default 1,2,4,8)")
    parser.add_argument("--ticks", type=int, default=400)
    parser.add_argument("--every", type=int, default=20, help="ticks between greedy checks")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="the results JSON")
    parser.add_argument("--figure", type=Path, help="also draw the figure here")
    parser.add_argument(
        "--replot", action="store_true", help="only draw --figure from an existing --out"
    )
    args = parser.parse_args()
    if args.replot:
        figure(json.loads(args.out.read_text()), args.figure)
        return
    config = str(args.config or CONFIG_DIR / f"uris-{args.dof}.toml")
    sizes = sorted(int(n) for n in args.robots.split(","))
    jobs = [(s, n, True) for s in args.seeds for n in sizes if n > 1]
    jobs += [(s, sizes[-1], False) for s in args.seeds]
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [
            pool.submit(trial, config, args.dof, s, n, p, args.ticks, args.every)
            for s, n, p in jobs
        ]
        trials = [f.result() for f in futures]
    apart = [t for t in trials if not t["pooled"]]
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for n in sizes:
        own = [t["time_to_90"]["0"] for t in apart]
        every = [
            None
            if any(t["time_to_90"][str(i)] is None for i in range(n))
            else max(t["time_to_90"][str(i)] for i in range(n))
            for t in apart
        ]
        pooled = (
            own
            if n == 1
            else [t["time_to_90"]["0"] for t in trials if t["pooled"] and t["robots"] == n]
        )
        table[str(n)] = {
            "per_robot": time_summary(own, args.ticks),
            "per_robot_all_reached": time_summary(every, args.ticks),
            "pooled": time_summary(pooled, args.ticks),
        }
    result = {
        "dof": args.dof,
        "config": config,
        "seeds": args.seeds,
        "ticks": args.ticks,
        "every": args.every,
        "sample_time": AppConfig().sample_time,
        "wall_seconds": time.perf_counter() - start,
        "table": table,
        "trials": trials,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"{args.dof}, seeds {args.seeds[0]}..{args.seeds[-1]}, checks every {args.every} ticks")
    print("N  per robot (robot 0)   all N robots (per robot)   pooled (robot 0)")
    for size, row in table.items():
        cells = []
        for k in ("per_robot", "per_robot_all_reached", "pooled"):
            r = row[k]
            q = r["quartiles"]
            cells.append(f"{r['median_ticks']:>5} [{q[0]}, {q[1]}] {r['reached']}/{r['runs']}")
        print(f"{size:<2} " + "   ".join(cells))
    print(f"wall {result['wall_seconds']:.0f} s; ticks of {result['sample_time']} s")
    if args.figure:
        figure(result, args.figure)


if __name__ == "__main__":
    main()

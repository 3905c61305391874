"""Digests of the mountain-car learner, to compare two CPUs (or two versions) bit for bit.

Two parts, each a SHA-1 of the results' bytes with the figures themselves:
- `kernels`: the compiled arithmetic alone, on inputs every CPU builds the same (a database of
  random-action transitions, the seeded initial weights): `SONQL.learn` (the numba batch step
  and the Polyak average) for `--steps` iterations, then the greedy-evaluation kernel on the
  10k fixed starts. This is what the kernels promise to give every CPU alike.
- `trials`: whole `train_sonql` trials (the benchmark's learner). Acting also takes numpy's
  forward pass, whose matmul (OpenBLAS) rounds differently on other CPUs, so a near-tie can
  flip one ε-greedy choice and the trial follows another path from there.

    .venv/bin/python bench/mountain_car_digest.py --out x86_64.json
    bench/aarch64.sh        # the same on an emulated aarch64 Python, then the comparison

`--against F` compares with another run's file and exits 1 if the kernels differ.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path
from typing import Any

import llvmlite.binding as llvm
import numpy as np
import torch

from plant_sim import mountain_car as mc
from sonqld.core.sonql import SONQL
from sonqld.core.torch_network import unaugment
from sonqld_bench.digest import sha1
from sonqld_bench.evaluation import car_steps, fixed_starts, greedy_lengths
from sonqld_bench.mountain_car import MOUNTAIN_CAR, train_sonql

N_NETS = 25


def kernels(steps: int, seed: int) -> dict[str, Any]:
    """`steps` learning iterations on a database of random-action transitions, then the
    greedy policies on the 10k fixed starts."""
    agent = SONQL(MOUNTAIN_CAR, n_nets=N_NETS, seed=seed)
    rng = np.random.default_rng([seed, 1])
    actions = MOUNTAIN_CAR.actions()
    for _ in range(2000):
        state = np.stack(mc.random_starts(rng, N_NETS), axis=1)
        force = actions[rng.integers(actions.size, size=N_NETS)]
        next_state, goal = car_steps(state, force)
        agent.observe(state, force, mc.reward(goal), next_state, goal)
    td = [agent.learn() for _ in range(steps)]
    layers = unaugment(agent.weights)
    p, v = fixed_starts(10_000)
    lengths = greedy_lengths(
        agent.greedy_layers(), MOUNTAIN_CAR, np.tile(p, (N_NETS, 1)), np.tile(v, (N_NETS, 1))
    )
    return {
        "database_sizes": agent.db.sizes().tolist(),
        "weights_sha1": sha1([a for layer in layers for a in layer]),
        "td_sha1": sha1(td),
        "lengths_sha1": sha1([lengths]),
        "fixed_10k": lengths.mean(axis=1).round(3).tolist(),
    }


def trials(iterations: int, seed: int) -> dict[str, Any]:
    run = train_sonql(
        MOUNTAIN_CAR, N_NETS, iterations, seed, max(1, iterations // 3), fresh_episodes=10_000
    )
    return {
        "weights_sha1": sha1([a for layer in run.layers for a in layer]),
        "evaluations_sha1": sha1([np.asarray(run.lengths)]),
        "fixed_10k": np.round(run.final_10k, 3).tolist(),
        "fresh_10k": np.round(run.final_fresh, 3).tolist(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300, help="learning iterations, kernels part")
    ap.add_argument("--iterations", type=int, default=3000, help="SONQL iterations a trial")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--against", type=Path, help="another run's file: exit 1 if kernels differ")
    args = ap.parse_args()
    torch.set_num_threads(1)
    digest = {
        "settings": {"steps": args.steps, "iterations": args.iterations, "seed": args.seed},
        "kernels": kernels(args.steps, args.seed),
        "trials": trials(args.iterations, args.seed),
        "machine": {
            "arch": platform.machine(),
            "llvm_cpu": llvm.get_host_cpu_name(),
            "torch": torch.__version__,
            "numpy": np.__version__,
        },
    }
    args.out.write_text(json.dumps(digest, indent=1))
    k, t = digest["kernels"], digest["trials"]
    print(
        f"{digest['machine']}: kernels: weights {k['weights_sha1'][:12]}, TD errors "
        f"{k['td_sha1'][:12]}, lengths {k['lengths_sha1'][:12]} (fixed-set mean "
        f"{np.mean(k['fixed_10k']):.3f}); trials: weights {t['weights_sha1'][:12]} "
        f"(fixed-set mean {np.mean(t['fixed_10k']):.3f}, fresh {np.mean(t['fresh_10k']):.3f})"
    )
    if args.against is None:
        return
    other = json.loads(args.against.read_text())
    if other["settings"] != digest["settings"]:
        raise SystemExit(f"{args.against} ran other settings: {other['settings']}")
    for part in ("kernels", "trials"):
        differ = [key for key, value in digest[part].items() if other[part].get(key) != value]
        verdict = f"differ in {differ}" if differ else "the same"
        print(f"{part} against {other['machine']}: {verdict}")
    if digest["kernels"] != other["kernels"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()

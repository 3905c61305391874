"""Learner throughput on the URIS task: sweeps/s of one `StreamLearner` (what `sonqld learn`
runs per stream) at the paper's settings, for a database of D samples.

    .venv/bin/python bench/learner_speed.py [--config deploy/config/uris-yaw.toml] [--sizes 50 120]

Each size: the first sweep (numba's compile or cache load), then the median over 5 windows of
1 s of sweeps/s in wall time and in this process's CPU time (on 2 shared cores the wall figure
moves with the load; CPU time is what one free core would give).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from plant_sim.uris.config import Dof
from schemas import LearningSample
from sonqld.appconfig import load
from sonqld.learning import StreamLearner


def filled(config_path: str, dof: str, size: int) -> StreamLearner:
    cfg = load(config_path)
    sonql = cfg.sonql(cfg.behaviour(), dof).model_copy(update={"density": 1e-9})
    learner = StreamLearner(sonql, seed=0)
    rng = np.random.default_rng(0)
    actions = sonql.actions()
    for seq in range(size):
        learner.add(
            LearningSample(
                seq=seq,
                stamp=0.3 * seq,
                state=rng.uniform(-1, 1, sonql.state_dim).tolist(),
                action=float(rng.choice(actions)),
                reward=float(rng.choice([-1.0, 0.0, 1.0])),
                next_state=rng.uniform(-1, 1, sonql.state_dim).tolist(),
            )
        )
    return learner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="deploy/config/uris-yaw.toml")
    parser.add_argument("--dof", default="yaw", choices=[d.value for d in Dof])
    parser.add_argument("--sizes", type=int, nargs="+", default=[50, 120])
    parser.add_argument("--windows", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for size in args.sizes:
        learner = filled(args.config, args.dof, size)
        t = time.perf_counter()
        learner.sweep()
        first = time.perf_counter() - t
        wall, cpu = [], []
        for _ in range(args.windows):
            t, c, n = time.perf_counter(), time.process_time(), 0
            while time.perf_counter() - t < 1.0:
                learner.sweep()
                n += 1
            wall.append(n / (time.perf_counter() - t))
            cpu.append(n / max(time.process_time() - c, 1e-9))
        print(
            f"D={learner.db_size:4d}: first sweep {first * 1e3:8.1f} ms; sweeps/s median "
            f"{np.median(wall):8.0f} wall, {np.median(cpu):8.0f} per CPU second"
        )


if __name__ == "__main__":
    main()

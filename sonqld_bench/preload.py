"""Imported by the benchmark's forkserver (`sonqld_bench.forkserver`), for the workers it
forks: torch, numba and the benchmark's modules, and the machine code of the learner's and the
greedy evaluation's numba kernels, from numba's on-disk cache (or compiled), each worker
would otherwise load for itself (≈ 0.5 s of the ≈ 3 s a spawned worker spent starting).

torch runs single-threaded from here on: a process forked after torch started its thread
pool would inherit a pool without its threads."""

from __future__ import annotations

import numpy as np
import torch

torch.set_num_threads(1)

from sonqld.core.network import init_layers  # noqa: E402  (after the thread count)
from sonqld.core.sonql import warm  # noqa: E402
from sonqld_bench import mountain_car  # noqa: E402
from sonqld_bench.evaluation import car_steps, greedy_lengths  # noqa: E402

warm(len(mountain_car.MOUNTAIN_CAR.hidden))
greedy_lengths(
    init_layers(mountain_car.MOUNTAIN_CAR.layer_sizes, np.random.default_rng(0)),
    mountain_car.MOUNTAIN_CAR,
    np.zeros((1, 1)),
    np.zeros((1, 1)),
)
car_steps(np.zeros((1, 2)), np.zeros(1))

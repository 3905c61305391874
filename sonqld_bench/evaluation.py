"""Greedy-policy evaluation on the mountain car, vectorised over episodes.

The paper's figure of merit is the average episode length (steps to the goal, 200 when the
goal is not reached) over random-start episodes of the greedy policy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from sonqld.core.config import SONQLConfig
from sonqld.core.network import Layers
from sonqld.core.torch_network import augment, q_all_actions

Policy = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.int64]]
"""Maps positions and velocities (n,) to action indices (n,) into `mountain_car.ACTIONS`."""

FORCES = np.asarray(mc.ACTIONS)


def episode_lengths(
    policy: Policy, position: NDArray[np.float64], velocity: NDArray[np.float64]
) -> NDArray[np.int64]:
    """Run one episode from each start with `policy`; return each episode's length (≤ 200)."""
    p, v = position.copy(), velocity.copy()
    length = np.full(p.shape, mc.MAX_STEPS, dtype=np.int64)
    running = np.arange(p.size)
    for step in range(1, mc.MAX_STEPS + 1):
        action = policy(p[running], v[running])
        p_next, v_next, goal = mc.step_batch(p[running], v[running], FORCES[action])
        p[running], v[running] = p_next, v_next
        length[running[goal]] = step
        running = running[~goal]
        if running.size == 0:
            break
    return length


def fixed_starts(n: int, seed: int = 2003) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A reproducible set of `n` random starts, shared by every method's final evaluation."""
    return mc.random_starts(np.random.default_rng(seed), n)


def greedy_lengths(
    layers: Layers,
    config: SONQLConfig,
    position: NDArray[np.float64],
    velocity: NDArray[np.float64],
) -> NDArray[np.int64]:
    """Episode lengths of each network's greedy policy: layers batched (T, ...), starts (T, E).

    All T × E episodes run side by side; finished ones are dropped as they end (each trial's
    running episodes are kept at the front of its row), so the cost follows the episodes still
    running, not the 200-step bound.
    """
    weights = augment(layers)
    n_nets, n_episodes = position.shape
    actions = torch.tensor(config.scale_action(config.actions()), dtype=torch.float32)
    forces = FORCES[: actions.numel()]
    p, v = position.copy(), velocity.copy()
    column = np.broadcast_to(np.arange(n_episodes), (n_nets, n_episodes)).copy()
    running = np.ones((n_nets, n_episodes), bool)
    length = np.full((n_nets, n_episodes), mc.MAX_STEPS, dtype=np.int64)
    rows = np.arange(n_nets)[:, None]
    for step in range(1, mc.MAX_STEPS + 1):
        scaled = config.scale_state(np.stack([p, v], axis=-1))
        states = np.concatenate([scaled, np.ones_like(scaled[..., :1])], axis=-1)
        with torch.no_grad():
            q = q_all_actions(weights, torch.from_numpy(states.astype(np.float32)), actions)
        action = q.argmax(dim=2).numpy()
        p, v, goal = mc.step_batch(p, v, forces[action])
        finished = goal & running
        length[rows, column] = np.where(finished, step, length[rows, column])
        running &= ~goal
        if not running.any():
            break
        order = np.argsort(~running, axis=1, kind="stable")[:, : running.sum(axis=1).max()]
        p, v = p[rows, order], v[rows, order]
        column, running = column[rows, order], running[rows, order]
    return length

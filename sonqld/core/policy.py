"""ε-greedy action choice over the discretised actions.

The policy only *proposes*: whatever is finally executed (after a higher-priority behaviour or
saturation) is what the learner must be told, because Q-learning is off-policy and learns from
what really happened.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def greedy(q: NDArray[np.floating]) -> NDArray[np.int64]:
    """Index of the best action along the last axis."""
    return np.argmax(q, axis=-1)


def epsilon_greedy(
    q: NDArray[np.floating], epsilon: float, rng: np.random.Generator
) -> NDArray[np.int64]:
    """With probability ε a uniformly random action, else the greedy one (per row of q)."""
    choice = greedy(q)
    explore = rng.random(choice.shape) < epsilon
    random_choice = rng.integers(0, q.shape[-1], choice.shape)
    return np.where(explore, random_choice, choice)


def epsilon_greedy_one(
    q: NDArray[np.floating], epsilon: float, rng: np.random.Generator
) -> tuple[int, bool]:
    """`epsilon_greedy` for one state's q (A,), and whether the choice was the random one: the
    same draws from `rng`, so the same choices and the same stream after, in scalar calls
    (≈ 7 µs against ≈ 40: the daemon's tick)."""
    best = int(q.argmax())  # the method: np.argmax's dispatch costs more than the search
    explore = rng.random() < epsilon
    random_choice = int(rng.integers(0, q.shape[-1]))
    return (random_choice, True) if explore else (best, False)


def run_start_probability(epsilon: float, hold: int) -> float:
    """The chance per free tick to start a run of `hold` random actions that makes a share ε
    of all actions random: ε / (hold − ε (hold − 1)); ε itself for runs of one."""
    return epsilon / (hold - epsilon * (hold - 1))


def nearest_action(
    actions: NDArray[np.floating], executed: NDArray[np.floating]
) -> NDArray[np.int64]:
    """Index of the discretised action closest to each executed value (for logging/plots)."""
    return np.argmin(
        np.abs(np.asarray(actions)[None, :] - np.atleast_1d(executed)[:, None]), axis=1
    )

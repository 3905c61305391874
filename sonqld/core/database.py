"""The learning-sample database: a homogeneous, bounded set of (s, a, r, s') samples.

The paper's rule: a new sample removes every stored sample whose (s, a, r) vector, on
normalised variables, lies closer than the density parameter τ (Euclidean). The database thus
grows while new regions are visited and stops growing once the reachable space is covered; τ,
not a capacity, sets its size. Old samples of a region are replaced by new ones, so the
database tracks a changing environment.

Storage is a set of fixed-capacity arrays with a validity mask, one row per independent
database (benchmark trials run side by side); a new sample takes the lowest free slot, so the
occupied prefix stays compact. An insert costs one vectorised distance computation over that
prefix, O(size), with no Python loop over samples.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]


class SampleDatabase:
    """`n_dbs` independent databases of scaled samples with density parameter τ."""

    ARRAYS = ("state", "action", "reward", "next_state", "terminal", "steps", "seq", "key", "valid")
    """The per-sample arrays, each (n_dbs, capacity, ...): all a copy of the database needs."""

    def __init__(self, n_dbs: int, state_dim: int, density: float, capacity: int = 256) -> None:
        if density <= 0.0:
            raise ValueError(f"density τ must be positive, got {density}")
        self.density = density
        self.n_dbs = n_dbs
        self.state_dim = state_dim
        self.state = np.zeros((n_dbs, capacity, state_dim), np.float32)
        self.action = np.zeros((n_dbs, capacity), np.float32)
        self.reward = np.zeros((n_dbs, capacity), np.float32)
        self.next_state = np.zeros((n_dbs, capacity, state_dim), np.float32)
        self.terminal = np.zeros((n_dbs, capacity), bool)
        self.steps = np.ones((n_dbs, capacity), np.int64)
        """Executed transitions each sample folds (`SONQLConfig.n_step`): discount γ^steps."""
        self.seq = np.zeros((n_dbs, capacity), np.int64)
        self.key = np.zeros((n_dbs, capacity, state_dim + 2), np.float32)
        self.valid = np.zeros((n_dbs, capacity), bool)
        self.used = 0
        """Length of the prefix that holds every valid sample (training reads [:, :used])."""
        self.changes = 0
        """Incremented by every insert (lets callers cache views of the stored samples)."""
        self.slots = np.zeros(n_dbs, np.int64)
        """The slot each database's last insert wrote (lets those caches update in place)."""

    @property
    def capacity(self) -> int:
        return self.valid.shape[1]

    def sizes(self) -> NDArray[np.int64]:
        return self.valid.sum(axis=1)

    def insert(
        self,
        state: F32,
        action: F32,
        reward: F32,
        scaled_reward: F32,
        next_state: F32,
        terminal: NDArray[np.bool_],
        seq: NDArray[np.int64] | None = None,
        steps: NDArray[np.int64] | None = None,
    ) -> NDArray[np.int64]:
        """Add one scaled sample to each database; return how many old samples each evicted.

        `state`, `action` and `scaled_reward` (each in [-1, 1]) form the distance key; `reward`
        is stored as given, for the TD target.
        """
        key = np.concatenate(
            [state, action[:, None], scaled_reward[:, None]], axis=1, dtype=np.float32
        )
        # the new key repeated along each row: a broadcast over a last axis of 4 costs 6x more
        stored = self.key[:, : self.used].reshape(self.n_dbs, -1)
        diff = (stored - np.tile(key, (1, self.used))).reshape(self.n_dbs, self.used, key.shape[1])
        d2 = np.einsum("tnk,tnk->tn", diff, diff)
        evict = self.valid[:, : self.used] & (d2 < self.density**2)
        self.valid[:, : self.used] &= ~evict
        slot = self._free_slots()
        rows = np.arange(self.n_dbs)
        self.state[rows, slot] = state
        self.action[rows, slot] = action
        self.reward[rows, slot] = reward
        self.next_state[rows, slot] = next_state
        self.terminal[rows, slot] = terminal
        self.seq[rows, slot] = 0 if seq is None else seq
        self.steps[rows, slot] = 1 if steps is None else steps
        self.key[rows, slot] = key
        self.valid[rows, slot] = True
        self.used = max(self.used, int(slot.max()) + 1)
        self.slots = slot
        self.changes += 1
        return evict.sum(axis=1)

    def _free_slots(self) -> NDArray[np.int64]:
        free = ~self.valid
        if not free.any(axis=1).all():
            self._grow()
            free = ~self.valid
        return np.argmax(free, axis=1)

    def _grow(self) -> None:
        """Double the capacity; only reached while τ still lets the database grow."""
        for name in self.ARRAYS:
            old = getattr(self, name)
            new = np.zeros((old.shape[0], 2 * old.shape[1], *old.shape[2:]), old.dtype)
            new[:, : old.shape[1]] = old
            setattr(self, name, new)

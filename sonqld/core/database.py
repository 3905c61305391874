"""The learning-sample database: a homogeneous, bounded set of (s, a, r, s') samples.

The paper's rule: a new sample removes every stored sample whose (s, a, r) vector, on
normalised variables, lies closer than the density parameter τ (Euclidean). The database thus
grows while new regions are visited and stops growing once the reachable space is covered; τ,
not a capacity, sets its size. Old samples of a region are replaced by new ones, so the
database tracks a changing environment.

Storage is a set of fixed-capacity arrays with a validity mask, one row per independent
database (benchmark trials run side by side); a new sample takes the lowest free slot, so the
occupied prefix stays compact. An insert costs one pass over that prefix, O(size), compiled
(`_evict`: numpy's dozen calls cost more than the arithmetic at a few hundred samples).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from sonqld.core.identity import same_objects

F32 = NDArray[np.float32]


class SampleDatabase:
    """`n_dbs` independent databases of scaled samples with density parameter τ."""

    ARRAYS = ("state", "action", "reward", "next_state", "terminal", "steps", "seq", "key", "valid")
    """The per-sample arrays, each (n_dbs, capacity, ...): all a copy of the database needs."""

    def __init__(self, n_dbs: int, state_dim: int, density: float, capacity: int = 256) -> None:
        if density <= 0.0:
            raise ValueError(f"density τ must be positive, got {density}")
        if capacity < 1:
            raise ValueError(f"a database holds at least one sample a row, got {capacity}")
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
        self._checked: tuple[NDArray[Any], ...] = ()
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
        n, width = self.n_dbs, self.state_dim
        given = (
            _rows("state", state, np.float32, (n, width)),
            _rows("action", action, np.float32, (n,)),
            _rows("reward", reward, np.float32, (n,)),
            _rows("scaled_reward", scaled_reward, np.float32, (n,)),
            _rows("next_state", next_state, np.float32, (n, width)),
            _rows("terminal", terminal, np.bool_, (n,)),
            _rows("seq", np.zeros(n, np.int64) if seq is None else seq, np.int64, (n,)),
            _rows("steps", np.ones(n, np.int64) if steps is None else steps, np.int64, (n,)),
        )
        self._check_arrays()
        state_rows, action_rows, scaled_rows = given[0], given[1], given[3]
        key = np.concatenate([state_rows, action_rows[:, None], scaled_rows[:, None]], axis=1)
        evicted = np.zeros(n, np.int64)
        slot = np.zeros(n, np.int64)
        density2 = np.float32(self.density**2)
        if _evict(self.key, self.valid, self.used, key, density2, evicted, slot):
            slot[slot < 0] = self.capacity  # full rows: the first slot of the new half
            self._grow()
        stored = (self.state, self.action, self.reward, self.next_state, self.terminal)
        self.used = _write(
            stored, self.seq, self.steps, self.key, self.valid, given, key, slot, self.used
        )
        self.slots = slot
        self.changes += 1
        return evicted

    def _check_arrays(self) -> None:
        """Refuse arrays that disagree on their shapes (a restore from a bad payload): the
        compiled insert checks no bounds."""
        n, capacity = self.n_dbs, self.capacity
        if not 0 <= self.used <= capacity:
            raise ValueError(f"the prefix {self.used} lies outside the capacity {capacity}")
        arrays = tuple(getattr(self, name) for name in self.ARRAYS)
        if same_objects(arrays, self._checked):
            return  # the arrays checked last time (held, so no other can take their place)
        per_sample = {"state": (self.state_dim,), "next_state": (self.state_dim,)}
        per_sample["key"] = (self.state_dim + 2,)
        for name, array in zip(self.ARRAYS, arrays, strict=True):
            want = (n, capacity, *per_sample.get(name, ()))
            if array.shape != want:
                raise ValueError(f"the database's {name} is {array.shape}, not {want}")
        self._checked = arrays

    def _grow(self) -> None:
        """Double the capacity: only when a row is full after the evictions, so only while τ
        still lets the database grow."""
        for name in self.ARRAYS:
            old = getattr(self, name)
            new = np.zeros((old.shape[0], 2 * old.shape[1], *old.shape[2:]), old.dtype)
            new[:, : old.shape[1]] = old
            setattr(self, name, new)


def _rows(name: str, value: object, dtype: type, shape: tuple[int, ...]) -> NDArray[Any]:
    """`value` as one row per database, of the stored dtype (the compiled insert checks no
    bounds, so a wrong shape is refused here)."""
    rows: NDArray[Any] = np.asarray(value, dtype)
    if rows.shape != shape:
        raise ValueError(f"an insert's {name} must be {shape}, got {rows.shape}")
    return rows


@njit(cache=True, error_model="numpy")
def _write(stored, seq, steps, keys, valid, given, key, slot, used):  # type: ignore[no-untyped-def]
    """Per database t, the new sample (its key among them) into slot[t], which turns valid:
    an insert's nine numpy assignments (≈ 3 µs each) in one call; returns the new prefix."""
    state, action, reward, _, next_state, terminal, new_seq, new_steps = given
    stored_state, stored_action, stored_reward, stored_next, stored_terminal = stored
    for t in range(state.shape[0]):
        n = slot[t]
        stored_state[t, n] = state[t]
        stored_action[t, n] = action[t]
        stored_reward[t, n] = reward[t]
        stored_next[t, n] = next_state[t]
        stored_terminal[t, n] = terminal[t]
        seq[t, n] = new_seq[t]
        steps[t, n] = new_steps[t]
        keys[t, n] = key[t]
        valid[t, n] = True
        used = max(used, n + 1)
    return used


@njit(cache=True, error_model="numpy")
def _evict(keys, valid, used, key, density2, evicted, slot):  # type: ignore[no-untyped-def]
    """Per database t: invalidate the samples of the prefix [:used] whose key lies closer than
    τ to key[t] (squared distance below `density2`, in float32), count them into evicted[t],
    and set slot[t] to the lowest free slot (−1 where the row is full; returns whether one is).
    The squares are summed four at a time in pairs, (d0² + d1²) + (d2² + d3²), as numpy's
    einsum sums them: for keys of up to four variables (states of two) the same samples are
    evicted bit for bit."""
    n_dbs, capacity, width = keys.shape
    full = False
    for t in range(n_dbs):
        free = -1
        for n in range(used):
            if valid[t, n]:
                distance2 = np.float32(0.0)
                k = 0
                while k + 4 <= width:
                    d0 = keys[t, n, k] - key[t, k]
                    d1 = keys[t, n, k + 1] - key[t, k + 1]
                    d2 = keys[t, n, k + 2] - key[t, k + 2]
                    d3 = keys[t, n, k + 3] - key[t, k + 3]
                    distance2 += (d0 * d0 + d1 * d1) + (d2 * d2 + d3 * d3)
                    k += 4
                for j in range(k, width):
                    d = keys[t, n, j] - key[t, j]
                    distance2 += d * d
                if distance2 < density2:
                    valid[t, n] = False
                    evicted[t] += 1
            if free < 0 and not valid[t, n]:
                free = n
        if free < 0 and used < capacity:
            free = used
        slot[t] = free
        full = full or free < 0
    return full

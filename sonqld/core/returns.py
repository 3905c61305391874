"""n-step transitions folded from consecutive one-step ones (`SONQLConfig.n_step`).

A transition continues the one before it when its state is that one's next state exactly (the
daemon sends the same numbers twice) and the one before did not end the episode. A run of n
such transitions folds into one: (s_t, a_t, r_t + γ r_t+1 + … + γⁿ⁻¹ r_t+n-1, s_t+n), learnt
with the discount γⁿ. A break (a transition that does not continue, a terminal one, or the
caller's `flush` after a gap in the stream) folds what is pending into shorter ones, so no
executed transition is left out and none crosses the break. Pure: no I/O, no randomness.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Transition:
    """One (s, a, r, s') with the number of executed transitions it folds (1: as executed)."""

    state: tuple[float, ...]
    action: float
    reward: float
    next_state: tuple[float, ...]
    terminal: bool = False
    seq: int = 0
    steps: int = 1


class NStepFolder:
    """Folds the transitions of one stream, in the order executed, into `n`-step ones."""

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n-step returns need n >= 1, got {n}")
        self.n = n
        self.gamma = gamma
        self.pending: deque[Transition] = deque()
        """The last n - 1 executed transitions at most, not yet the start of a folded one."""

    def push(self, t: Transition) -> list[Transition]:
        """Add the next executed transition; return the folded ones it completes (oldest first)."""
        out = [] if not self.pending or self._continues(t) else self.flush()
        self.pending.append(t)
        if t.terminal:
            out += self.flush()
        elif len(self.pending) == self.n:
            out.append(self._fold())
            self.pending.popleft()
        return out

    def flush(self) -> list[Transition]:
        """Fold every pending transition up to the last one (a break in the stream)."""
        out = []
        while self.pending:
            out.append(self._fold())
            self.pending.popleft()
        return out

    def _continues(self, t: Transition) -> bool:
        last = self.pending[-1]
        return not last.terminal and t.state == last.next_state

    def _fold(self) -> Transition:
        first, last = self.pending[0], self.pending[-1]
        return Transition(
            state=first.state,
            action=first.action,
            reward=sum(self.gamma**i * t.reward for i, t in enumerate(self.pending)),
            next_state=last.next_state,
            terminal=last.terminal,
            seq=first.seq,
            steps=len(self.pending),
        )

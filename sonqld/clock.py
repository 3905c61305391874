"""The daemon's tick clock in real and scaled time, pure: when each reading is expected.

Plant and daemon count the same period, so only the phase is unknown: reading k is expected
at t0 + k · period, t0 set by the first reading and then following the readings' arrivals.
A tick wakes `spin` before the expected arrival (sleep alone wakes late under load) and waits
for the reading at most `wait` past it (never more than half a period minus `spin`, so the
loop stays free for the rest). No I/O and no clock of its own: every time comes in as an
argument, so tests drive it with made-up arrivals.
"""

from __future__ import annotations


class TickClock:
    """See the module docstring; times are `time.monotonic()` seconds."""

    def __init__(self, period: float, spin: float, wait: float) -> None:
        if period <= 0:
            raise ValueError(f"period must be positive, got {period}")
        self.period = period
        self.spin = spin
        self.wait = min(wait, max(period / 2 - spin, 0.0))
        self.t0: float | None = None
        self.k = 0
        self.phase_jumps = 0
        """Arrivals outside their tick's wait: each moved the clock by a quarter of its error."""
        self.missed = 0
        """Expected arrivals skipped because a tick ran past the next one's wait."""

    @property
    def started(self) -> bool:
        return self.t0 is not None

    def start(self, arrival: float) -> float:
        """The first reading came at `arrival`: it is reading 0; the tick expected now."""
        self.t0, self.k = arrival, 0
        return arrival

    def expected(self) -> float:
        """When the current tick's reading is due."""
        assert self.t0 is not None, "clock not started"
        return self.t0 + self.k * self.period

    def wake(self, expected: float) -> float:
        """When the tick for a reading due at `expected` stops sleeping."""
        return expected - self.spin

    def limit(self, expected: float) -> float:
        """How long that tick waits for its reading."""
        return expected + self.wait

    def follow(self, arrival: float) -> None:
        """Keep the expected arrivals on the actual ones.

        The clock follows each arrival's distance to the nearest expected one with gain 1/16
        (one jittery frame moves it little), 1/4 when the reading fell outside its tick's
        wait (a new plant, another phase).
        """
        assert self.t0 is not None, "clock not started"
        error = arrival - self.t0
        error -= round(error / self.period) * self.period
        if -self.spin <= error <= self.wait:
            self.t0 += error / 16.0
        else:
            self.t0 += error / 4.0
            self.phase_jumps += 1

    def advance(self, now: float) -> float:
        """The next tick's expected arrival, seen at `now`; a tick that overran whole periods
        skips them (counted in `missed`), never bursts to catch up."""
        assert self.t0 is not None, "clock not started"
        self.k += 1
        nxt = self.t0 + self.k * self.period
        if nxt + self.wait <= now:
            skipped = int((now - nxt - self.wait) // self.period) + 1
            self.missed += skipped
            self.k += skipped
            nxt = self.t0 + self.k * self.period
        return nxt

"""The controller's latency as the plant sees it: from a reading's put to the command that
answers it.

A command carries the stamp of the reading it answers (`VelocityCommand.stamp`,
`Action.stamp`), so the plant can time the whole loop on its own clock: both hops over the
bus, the daemon's hand-over and its tick. The daemon's own `reading_to_command` starts later,
when its subscriber's callback runs; this is the figure a robot's hardware would see.
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path

KEEP_STAMPS = 64
"""Readings remembered while unanswered: a command for an older one is not timed."""
KEEP_TRIPS = 100_000
"""Round trips kept: a plant that runs for days keeps flat memory."""


class RoundTrips:
    """Reading put → first command with its stamp, s, on `time.monotonic()`.

    `sent` runs on the plant's loop, `answered` on Zenoh's thread: they share only the dict,
    each touching it with single operations (atomic under the GIL; no iteration over it, which
    the other thread could change), and a stamp is timed once, by the first command that
    answers it.
    """

    def __init__(self) -> None:
        self._put: dict[float, float] = {}
        self._order: deque[float] = deque()
        """The stamps sent, oldest first (the loop's thread only)."""
        self.seconds: deque[float] = deque(maxlen=KEEP_TRIPS)

    def sent(self, stamp: float) -> None:
        """A reading stamped `stamp` is being put now."""
        self._put[stamp] = time.monotonic()
        self._order.append(stamp)
        if len(self._order) > KEEP_STAMPS:
            self._put.pop(self._order.popleft(), None)

    def answered(self, stamp: float, arrival: float) -> None:
        """A valid command answering the reading stamped `stamp` arrived at `arrival`."""
        put = self._put.pop(stamp, None)
        if put is not None:
            self.seconds.append(arrival - put)


def dump(path: Path, trips: dict[str, RoundTrips]) -> None:
    """Write {"round_trip": {robot: [s, ...]}} to `path` (whole, then renamed)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"round_trip": {r: list(t.seconds) for r, t in trips.items()}}))
    tmp.replace(path)

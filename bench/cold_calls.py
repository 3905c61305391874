"""How much a call costs when the same call last ran d ms ago: the daemon's tick runs once
per period, so it always runs "cold" this way.

Times `schemas.decode` of a SensorReading (the first thing a tick does) right after the
thread has busy-waited d ms, for d from 0 to 10 ms, median of 300 calls each. On the shared
VM the cost grows ten-fold within 10 ms even though nothing else ran on the thread; this
is why the daemon rehearses its tick just before a reading is due
(`daemon.realtime.rehearse`).

    .venv/bin/python bench/cold_calls.py
"""

from __future__ import annotations

import time

import numpy as np

from schemas import SensorReading, decode, encode
from schemas.examples import examples

GAPS_MS = (0.0, 0.01, 0.1, 0.3, 1.0, 3.0, 10.0)
CALLS = 300


def busy_wait(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def main() -> None:
    reading = next(m for m in examples() if isinstance(m, SensorReading))
    payload = encode(reading)
    for gap in GAPS_MS:
        costs = []
        for _ in range(CALLS):
            busy_wait(gap / 1e3)
            start = time.perf_counter()
            decode("bench", payload, SensorReading)
            costs.append(time.perf_counter() - start)
        print(f"after {gap:5.2f} ms busy: decode p50 {np.median(costs) * 1e6:6.1f} µs")


if __name__ == "__main__":
    main()

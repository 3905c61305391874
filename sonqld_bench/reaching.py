"""When a policy that is still learning reaches a share of a reference's score and stays
there: the time-to-90 %-of-PD figure of the URIS benchmarks (bench/uris_parity.py --every,
bench/fleet_learning.py)."""

from __future__ import annotations

import statistics
from typing import Any

TARGET = 0.9
"""The share of the reference's score (PD's, for URIS) that counts as reached."""


def first_time_to_stay(ticks: list[int], ratios: list[float]) -> int | None:
    """The first checked tick from which every ratio is ≥ TARGET; None if the last is not."""
    reached: int | None = None
    for tick, ratio in zip(ticks, ratios, strict=True):
        if ratio < TARGET:
            reached = None
        elif reached is None:
            reached = tick
    return reached


def time_summary(times: list[int | None], ticks: int) -> dict[str, Any]:
    """Median and quartiles of the times (ticks), a run that never stayed there counted as
    beyond the run (`ticks` + 1), so the order statistics stay honest while under half are."""
    censored = [ticks + 1 if t is None else t for t in times]
    q = (
        statistics.quantiles(censored, n=4, method="inclusive")
        if len(censored) > 1
        else censored * 3
    )
    return {
        "median_ticks": statistics.median(censored),
        "quartiles": [q[0], q[2]],
        "reached": sum(t is not None for t in times),
        "never": sum(t is None for t in times),
        "runs": len(times),
    }

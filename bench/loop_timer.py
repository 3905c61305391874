"""How late asyncio's timers fire: the clocked daemon sleeps in `loop.call_at` until shortly
before each reading is due, and a timer that fires after the reading came costs the tick its
hand-over-free path (`sonqld.daemon.ClockedDriver`).

One asyncio loop at SCHED_FIFO 20 where allowed (as the daemon asks), a timer every 15 ms (the
daemon's period at 20×), each set for an exact `loop.time()`; prints the lateness of its
callbacks. The epoll selector rounds each timeout up to a whole ms, so the lateness spreads
over about 0 to 1 ms even on an idle machine (`LOOP_TIMER_RESOLUTION`).

    .venv/bin/python bench/loop_timer.py [--timers 400]
"""

from __future__ import annotations

import argparse
import asyncio
import os

import numpy as np

PERIOD_S = 0.015


async def lateness(timers: int) -> list[float]:
    loop = asyncio.get_running_loop()
    late: list[float] = []
    done = asyncio.Event()

    def fire(when: float) -> None:
        late.append(loop.time() - when)
        if len(late) == timers:
            done.set()
        else:
            loop.call_at(when + PERIOD_S, fire, when + PERIOD_S)

    start = loop.time() + PERIOD_S
    loop.call_at(start, fire, start)
    await done.wait()
    return late


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--timers", type=int, default=400)
    args = ap.parse_args()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        policy = "SCHED_FIFO 20"
    except PermissionError:
        policy = "normal scheduling (no CAP_SYS_NICE)"
    ms = np.asarray(asyncio.run(lateness(args.timers))) * 1e3
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    print(
        f"{args.timers} loop.call_at timers, {policy}: lateness p50 {p50:.3f} ms, "
        f"p90 {p90:.3f}, p99 {p99:.3f}, max {ms.max():.3f}"
    )


if __name__ == "__main__":
    main()

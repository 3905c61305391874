"""Plant simulators: the URIS underwater robot in its tank and the paper's mountain car."""

import logging
import os


def run_at_fifo(priority: int | None, log: logging.Logger) -> None:
    """SCHED_FIFO at `priority` for this process (call before zenoh.open: its threads inherit
    it), as a plant's own frame clock would run; where refused, say so and go on."""
    if priority is None:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        log.warning("SCHED_FIFO refused (%s): normal scheduling", exc)

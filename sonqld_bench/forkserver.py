"""The benchmark's worker processes, forked from one server that has imported torch and numba
and loaded the kernels' machine code (`sonqld_bench.preload`): that costs ≈ 3 s of CPU once,
not once per worker, and the CLI starts the server first thing, so that it loads while the
main process imports. Each worker is a fork of a process that has run no thread: torch and
numba start theirs in the worker, single-threaded (`mountain_car._init_worker`)."""

from __future__ import annotations

import multiprocessing
from multiprocessing import forkserver
from multiprocessing.context import ForkServerContext

PRELOAD = "sonqld_bench.preload"


def context() -> ForkServerContext:
    """The forkserver context, with the preload set (before the server starts)."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([PRELOAD])
    return ctx


def start() -> None:
    """Start the server now; it loads in the background, and the first worker waits for it."""
    context()
    forkserver.ensure_running()

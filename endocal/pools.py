"""The start method of the project's worker processes (build-dataset's pool, the simulator's specimen pool)."""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.context import BaseContext


def worker_context(preload: list[str]) -> BaseContext:
    """A multiprocessing context whose workers do not inherit this process's threads.

    Workers fork from a forkserver that imported ``preload`` once (fast starts); a plain fork of a process that has
    run OpenCV (its thread pool) or holds a progress-bar lock can deadlock in the child, which then waits forever.
    Where there is no forkserver (Windows, macOS defaults aside), spawn re-imports everything per worker.
    """
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(preload)
        return ctx
    return mp.get_context("spawn")

"""The project's worker processes: their start method (build-dataset's pool, the simulator's specimen pool, the SfM
baseline's sequences), how many cores they may use, and OpenCV kept out of the way of the project's own threads."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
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


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a process pool now (Ctrl-C, SIGTERM, a failure elsewhere): cancel the tasks not yet started and terminate
    the workers running one, then wait for them to exit. Leaving the pool's ``with`` block would instead wait for
    every queued task (the executor has no public call for this before Python 3.14)."""
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        process.terminate()
    for process in workers:
        process.join(5.0)


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity where the OS reports one (``taskset``, a container's
    cpuset), else every core of the machine. ``os.cpu_count()`` counts the machine, so a pool sized by it
    oversubscribes a process pinned to fewer cores."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@contextlib.contextmanager
def opencv_single_threaded() -> Iterator[None]:
    """OpenCV without its thread pool inside the block: its per-frame calls are on small images, where the pool costs
    more than it saves (on a loaded machine much more), and the caller's own threads and processes are the
    parallelism."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(threads)

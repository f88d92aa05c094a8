"""Process groups for DistributedDataParallel: from ``torchrun``'s environment, or spawned locally for ``--ddp``.

gloo on CPU (how it is tested), nccl on CUDA. Rank 0 alone writes the run directory.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from endocal.pools import usable_cores


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the group (``world == 1`` when not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def under_torchrun() -> bool:
    """True when ``torchrun`` (or any launcher setting WORLD_SIZE > 1) started this process."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def init(device_type: str) -> DistInfo:
    """Join the process group described by the environment (RANK, WORLD_SIZE, MASTER_ADDR/PORT)."""
    if not under_torchrun():
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_type == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", dist.get_rank())))


def shutdown() -> None:
    """Leave the process group if one was joined."""
    if dist.is_initialized():
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _entry(rank: int, world: int, port: int, fn: Callable[..., Any], args: tuple) -> None:
    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(max(1, usable_cores() // world))  # as torchrun does: no oversubscribed cores
    fn(*args)


def spawn(nproc: int, fn: Callable[..., Any], *args: Any) -> None:
    """Run ``fn(*args)`` in ``nproc`` fresh processes that form one group (what ``torchrun`` would do locally).
    Stopped by Ctrl-C or SIGTERM (``KeyboardInterrupt`` here), it terminates them: left alone they would train on,
    and the interpreter's exit would wait for them."""
    context = torch.multiprocessing.start_processes(_entry, args=(nproc, _free_port(), fn, args), nprocs=nproc,
                                                    join=False, start_method="spawn")
    try:
        while not context.join():
            pass
    except KeyboardInterrupt:
        for process in context.processes:
            process.terminate()
        for process in context.processes:
            process.join(10.0)
        raise


def all_mean(total: float, count: int, device: torch.device) -> float:
    """Global mean of a quantity summed to ``total`` over ``count`` items on each process."""
    if not dist.is_initialized():
        return total / max(count, 1)
    buf = torch.tensor([total, float(count)], dtype=torch.float64, device=device)
    dist.all_reduce(buf)
    return float(buf[0] / buf[1].clamp(min=1))


def barrier() -> None:
    """Wait for every process (no-op alone)."""
    if dist.is_initialized():
        dist.barrier()

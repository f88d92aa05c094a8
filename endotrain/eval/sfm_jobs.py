"""The SfM baseline's runs over a split's sequences: one job per sequence, in parallel worker processes when COLMAP
runs single-threaded.

One-thread COLMAP is what makes a rerun give the same trajectories (``endotrain.eval.baselines.sfm``), and it
leaves the other cores idle: each sequence is an independent reconstruction, so the sequences run side by side, each
in a fresh process (COLMAP's random state then never depends on which sequence a worker ran before), and the
trajectories are the same as one after the other.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.dataset.shard import SequenceData, read_shard
from endocal.errors import EndoError
from endotrain.eval.baselines.source_frames import SfMImages, undistorted_source

if TYPE_CHECKING:
    from endotrain.eval.baselines.sfm import SfMResult
    from endotrain.eval.evaluate import EvalConfig


@dataclass
class SfMRun:
    """One sequence's SfM outcome: what it ran on, the result (None if it failed, with ``error`` saying why)."""

    source: str | None
    result: SfMResult | None
    notes: list[str] = field(default_factory=list)
    error: str | None = None


def sfm_images(manifest: dict[str, Any], dataset: Path, seq_id: str, seq: SequenceData, K_shard: np.ndarray,
               cfg: EvalConfig, work: Path | None, notes: list[str]) -> SfMImages:
    """The frames SfM runs on: the undistorted source video (``cfg.sfm_size`` px, default its own resolution),
    or the shard frames when that size is the shard's or the source video cannot be read (said in ``notes``)."""
    shard_images = SfMImages(seq.images, seq.mask, K_shard, f"shard frames, {seq.mask.shape[0]} px")
    if cfg.sfm_size == seq.mask.shape[0]:
        return shard_images
    try:
        return undistorted_source(manifest, dataset, seq_id, seq.attrs, len(seq), cfg.sfm_size, work)
    except EndoError as err:
        notes.append(f"{seq_id}: {err}; SfM ran on the {shard_images.source}")
        return shard_images


def run_sequence(manifest: dict[str, Any], dataset: Path, seq_id: str, seq: SequenceData | Path, K_sfm: np.ndarray,
                 cfg: EvalConfig, workdir: str | os.PathLike | None,
                 stage: Callable[[str], None] | None = None) -> SfMRun:
    """SfM on one sequence (``seq`` its shard data, or the shard's path in a worker process); a failure is
    returned as ``error``."""
    from endotrain.eval.baselines.sfm import run_sfm

    if isinstance(seq, Path):
        seq = read_shard(seq)
    work = Path(workdir) / "sfm" / seq_id if workdir is not None else None
    run = SfMRun(None, None)
    try:
        sfm_in = sfm_images(manifest, dataset, seq_id, seq, K_sfm, cfg, work, run.notes)
        run.source = sfm_in.source
        run.result = run_sfm(sfm_in.images, sfm_in.mask, sfm_in.K, seq_id, frames=np.flatnonzero(seq.valid),
                             workdir=work, mapper=cfg.sfm_mapper, num_threads=cfg.sfm_threads, stage=stage)
    except Exception as err:  # a mapper crash on one sequence loses that sequence, not the report
        run.error = f"{type(err).__name__}: {err}"
    return run


class SfMRunner:
    """Every sequence's SfM for one evaluation: started in worker processes at once (one per core, a fresh process
    per sequence) when COLMAP runs on one thread and there are several sequences and cores, else run one at a time
    when asked for. Use it as a context manager: leaving it stops the workers."""

    def __init__(self, manifest: dict[str, Any], dataset: Path, shards: Mapping[str, Path], K_sfm: np.ndarray,
                 cfg: EvalConfig, workdir: str | os.PathLike | None) -> None:
        self.args = (manifest, dataset)
        self.K_sfm, self.cfg, self.workdir = K_sfm, cfg, workdir
        self.pool: ProcessPoolExecutor | None = None
        self.futures: dict[str, Future] = {}
        workers = min(len(shards), os.cpu_count() or 1)
        if cfg.sfm_threads == 1 and workers > 1:
            import multiprocessing

            # spawn: the evaluating process has torch's thread pools running, which a fork would copy mid-state.
            self.pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                            max_tasks_per_child=1)
            self.futures = {seq_id: self.pool.submit(run_sequence, manifest, dataset, seq_id, Path(path), K_sfm, cfg,
                                                     workdir) for seq_id, path in shards.items()}

    @property
    def parallel(self) -> bool:
        """Whether the sequences run in worker processes."""
        return self.pool is not None

    def run(self, seq_id: str, seq: SequenceData, stage: Callable[[str], None] | None = None) -> SfMRun:
        """Sequence ``seq_id``'s run: its worker's result, or SfM run here and now (``stage`` told each stage)."""
        if seq_id not in self.futures:
            return run_sequence(*self.args, seq_id, seq, self.K_sfm, self.cfg, self.workdir, stage)
        try:
            return self.futures[seq_id].result()
        except Exception as err:  # a worker that died (out of memory, a crash in COLMAP): BrokenProcessPool
            return SfMRun(None, None, error=f"its worker process failed ({type(err).__name__}: {err})")

    def __enter__(self) -> SfMRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

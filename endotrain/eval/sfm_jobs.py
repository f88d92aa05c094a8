"""The SfM baseline's runs over a split's sequences: one job per sequence, in parallel worker processes when COLMAP
runs single-threaded.

One-thread COLMAP is what makes a rerun give the same trajectories (``endotrain.eval.baselines.sfm``), and it
leaves the other cores idle: each sequence is an independent reconstruction, so the sequences run side by side, each
in a fresh process (a worker's memory goes back when its reconstruction ends), with the same trajectories as one
after the other (``tests/test_eval.py`` compares the two).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.dataset.shard import SequenceData, read_shard
from endocal.errors import EndoError
from endocal.pools import stop_pool, usable_cores, worker_context
from endotrain.eval.baselines.source_frames import SOURCE_FRAMES, SfMImages, undistorted_source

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
               cfg: EvalConfig, work: Path, notes: list[str]) -> SfMImages:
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

    run = SfMRun(None, None)
    try:
        if isinstance(seq, Path):
            seq = read_shard(seq, images="lazy")
        # Without a workdir the decoded source frames (a memmap of up to several GB) and the models go to a
        # temporary folder that is removed with them.
        with (tempfile.TemporaryDirectory(prefix=f"endo-sfm-{seq_id}-") if workdir is None
              else contextlib.nullcontext(Path(workdir) / "sfm" / seq_id)) as where:
            work = Path(where)
            try:
                sfm_in = sfm_images(manifest, dataset, seq_id, seq, K_sfm, cfg, work, run.notes)
                run.source = sfm_in.source
                run.result = run_sfm(sfm_in.images, sfm_in.mask, sfm_in.K, seq_id, frames=np.flatnonzero(seq.valid),
                                     workdir=work, mapper=cfg.sfm_mapper, num_threads=cfg.sfm_threads, stage=stage)
            finally:
                sfm_in = None  # closes the memmap of the decoded source video, scratch too, also when SfM failed:
                (work / SOURCE_FRAMES).unlink(missing_ok=True)  # a report keeps only the models
    except Exception as err:  # a mapper crash on one sequence loses that sequence, not the report
        run.error = f"{type(err).__name__}: {err}"
    return run


class SfMRunner:
    """Every sequence's SfM for one evaluation: started in worker processes at once (one per usable core, a fresh
    process per sequence) when COLMAP runs on one thread and there are several sequences and cores, else run one at
    a time when asked for. Use it as a context manager: leaving it on an error stops the workers at once."""

    def __init__(self, manifest: dict[str, Any], dataset: Path, shards: Mapping[str, Path], K_sfm: np.ndarray,
                 cfg: EvalConfig, workdir: str | os.PathLike | None) -> None:
        self.manifest, self.dataset = manifest, dataset
        self.K_sfm, self.cfg, self.workdir = K_sfm, cfg, workdir
        self.pool: ProcessPoolExecutor | None = None
        self.futures: dict[str, Future[SfMRun]] = {}
        self.workers = min(len(shards), usable_cores())
        if cfg.sfm_threads == 1 and self.workers > 1:
            # not a fork: the evaluating process has torch's thread pools running, which a fork would copy mid-state
            self.pool = ProcessPoolExecutor(self.workers, mp_context=worker_context(["endotrain.eval.sfm_jobs"]),
                                            max_tasks_per_child=1)
            try:
                for seq_id, path in shards.items():
                    self.futures[seq_id] = self.pool.submit(run_sequence, manifest, dataset, seq_id, Path(path),
                                                            K_sfm, cfg, workdir)
            except BaseException:
                self._stop()
                raise

    @property
    def parallel(self) -> bool:
        """Whether the sequences run in worker processes."""
        return self.pool is not None

    def run(self, seq_id: str, seq: SequenceData, stage: Callable[[str], None] | None = None) -> SfMRun:
        """Sequence ``seq_id``'s run: its worker's result, or SfM run here and now (``stage`` told each stage).

        When a worker process dies (killed for memory, a crash inside COLMAP) the pool breaks and every sequence
        not yet finished loses its worker; each of those is run again here, one after the other, and says so.
        """
        if seq_id not in self.futures:
            return self._here(seq_id, seq, stage)
        try:
            return self.futures[seq_id].result()
        except BrokenProcessPool as err:
            run = self._here(seq_id, seq, stage)
            run.notes.append(f"{seq_id}: SfM ran again in the main process: the worker pool broke ({err})")
            return run
        except Exception as err:  # the run's own failures come back as its error: this is the worker's (pickling)
            return SfMRun(None, None, error=f"its worker process failed ({type(err).__name__}: {err})")

    def _here(self, seq_id: str, seq: SequenceData, stage: Callable[[str], None] | None) -> SfMRun:
        return run_sequence(self.manifest, self.dataset, seq_id, seq, self.K_sfm, self.cfg, self.workdir, stage)

    def _stop(self) -> None:
        """Shut the pool down without waiting for reconstructions still running: their results are not wanted."""
        assert self.pool is not None
        stop_pool(self.pool)

    def __enter__(self) -> SfMRunner:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if self.pool is None:
            return
        if exc_type is not None:
            self._stop()
        else:
            self.pool.shutdown(cancel_futures=True)

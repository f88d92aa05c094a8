"""What ``endo eval`` shows while it runs: one job over the split (units: frames), a bar per sequence stepping
through its methods and SfM's named stages, and one line per finished sequence with every method's mean error."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from endocal.progress import JobProgress
    from endotrain.eval.evaluate import MethodResult


class EvalProgress:
    """Drives a ``JobProgress`` (or nothing) through the sequences of an evaluation.

    Each sequence weighs its frame count, shared evenly by its ``methods`` steps (window predictors, trajectories,
    SfM), so the job's ETA is the split's remaining frames at the mean rate so far.
    """

    def __init__(self, job: JobProgress | None, frames: Mapping[str, int], methods: int) -> None:
        self.job = job
        self.frames = dict(frames)
        self.methods = max(methods, 1)
        self.done_sequences = 0
        if job is not None:
            job.set_total(sum(self.frames.values()))

    def sequence(self, seq_id: str) -> None:
        """A sequence starts: its own bar on a terminal."""
        if self.job is not None:
            self.job.part(seq_id, total=self.methods)
            self.job.stage(f"{seq_id} ({self.done_sequences + 1}/{len(self.frames)})")

    def method(self, seq_id: str, name: str) -> None:
        """Method ``name`` starts on ``seq_id``."""
        if self.job is not None:
            self.job.stage(f"{seq_id} ({self.done_sequences + 1}/{len(self.frames)}): {name}")

    def method_done(self, seq_id: str) -> None:
        """The method that ran on ``seq_id`` finished."""
        if self.job is not None:
            self.job.advance(self.frames[seq_id] / self.methods)
            self.job.update_part(seq_id, advance=1)

    def sfm_stage(self, seq_id: str) -> Callable[[str], None]:
        """A callback naming SfM's stages on ``seq_id`` (for ``run_sfm(stage=...)``)."""
        return lambda stage: self.method(seq_id, f"SfM {stage}")

    def sequence_done(self, seq_id: str, results: Sequence[MethodResult]) -> None:
        """One line for the log: each method's mean window error and coverage on ``seq_id``."""
        self.done_sequences += 1
        if self.job is None:
            return
        parts = []
        for res in results:
            n = len(res.trans_mm[-1]) if res.trans_mm and res.sequence and res.sequence[-1] == seq_id else 0
            err = f"{float(np.mean(res.trans_mm[-1])):.3f} mm" if n else "no windows"
            parts.append(f"{res.name} {err} ({res.coverage_pct([seq_id]):.0f}% covered)")
        self.job.milestone(f"sequence {self.done_sequences}/{len(self.frames)} {seq_id}: " + "; ".join(parts))

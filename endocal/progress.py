"""Progress of one long job (training, hand-eye detection, evaluation): the whole job's ETA, not one part's.

On a terminal a ``JobProgress`` shows one bar for the whole job (what runs now, done / total, elapsed, ETA) and, when
the job has parts (an evaluation's sequences), a bar for the current part. Elsewhere (a cluster job's log, output
piped to a file) it draws nothing and prints one plain, flushed line per milestone (an epoch, a sequence) instead.

The ETA is the whole job's: ``remaining units x (time since the work began) / units done``. The clock starts when
the total is set, so a one-off setup (loading a dataset) is shown in the elapsed time but not extrapolated, while
recurring overheads that are not counted in units (a validation pass after each epoch) are.
"""

from __future__ import annotations

import math
import time
from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn, TimeElapsedColumn
from rich.text import Text


def format_seconds(seconds: float | None) -> str:
    """``H:MM:SS`` (``-:--:--`` when unknown)."""
    if seconds is None or not math.isfinite(seconds):
        return "-:--:--"
    s = int(round(max(seconds, 0.0)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def job_eta(done: float, total: float | None, work_s: float, done_before: float = 0.0) -> float | None:
    """Seconds left for ``total - done`` units at the mean rate of the ``done - done_before`` units that took
    ``work_s`` (None before the first unit or without a total)."""
    if total is None or done <= done_before or work_s <= 0:
        return None
    return max(total - done, 0.0) * work_s / (done - done_before)


class _JobEtaColumn(ProgressColumn):
    """The whole job's ETA from ``JobProgress.eta_s`` (rich's own column extrapolates a recent window of one task)."""

    def __init__(self, job: JobProgress) -> None:
        super().__init__()
        self.job = job

    def render(self, task: Task) -> Text:
        if task.id != self.job.task_id:
            return Text("")
        return Text(f"ETA {format_seconds(self.job.eta_s())}", style="progress.remaining")


class JobProgress:
    """One long job's progress: a bar (terminal) or one plain line per milestone (anything else).

    ``set_total(units)`` starts the ETA clock; ``advance(units)`` counts work done; ``stage(text)`` names what runs
    now; ``part(name, total)`` starts a part (its own bar on a terminal); ``milestone(text)`` prints a line with the
    elapsed time and the job's ETA (above the bars on a terminal, flushed elsewhere). ``plain_every`` > 0 also
    prints a milestone each time another ``1 / plain_every`` of the total is done (for jobs without natural parts,
    such as frame-by-frame detection), in plain mode only.
    """

    def __init__(self, title: str, console: Console, total: float | None = None, plain: bool | None = None,
                 plain_every: int = 0) -> None:
        self.title = title
        self.console = console
        self.plain = not console.is_terminal if plain is None else plain
        self.plain_every = plain_every
        self.started = time.perf_counter()
        self.work_started: float | None = None
        self.total: float | None = None
        self.done = 0.0
        self._done_at_start = 0.0
        self._stage = ""
        self._last_mark = 0
        self._parts: dict[str, int] = {}
        self._current_part: str | None = None
        self._bar: Progress | None = None
        self.task_id: int | None = None
        if not self.plain:
            self._bar = Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), _JobEtaColumn(self), console=console, transient=False)
            self.task_id = self._bar.add_task(title, total=None)
        if total is not None:
            self.set_total(total)

    def __enter__(self) -> JobProgress:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._bar is not None:
            # A job that failed leaves its one error line, not a half-filled bar above it.
            self._bar.live.transient = exc_type is not None
            self._bar.stop()

    def elapsed_s(self) -> float:
        """Seconds since the job began (setup included)."""
        return time.perf_counter() - self.started

    def eta_s(self) -> float | None:
        """Seconds the whole job still needs at its mean rate since ``set_total`` (None while unknown)."""
        if self.work_started is None:
            return None
        return job_eta(self.done, self.total, time.perf_counter() - self.work_started, self._done_at_start)

    def set_total(self, total: float, done: float = 0.0) -> None:
        """Fix the job's size in units (``done`` of them already, e.g. epochs of a resumed run) and start the ETA
        clock."""
        self.total, self.done = float(total), float(done)
        self._done_at_start = float(done)
        self.work_started = time.perf_counter()
        self._refresh()

    def stage(self, text: str) -> None:
        """Name what the job does now (shown beside the title on a terminal)."""
        self._stage = text
        self._refresh()

    def add_total(self, units: float) -> None:
        """Grow (or shrink) the job by ``units`` as its parts become known, keeping the ETA clock running."""
        if self.work_started is None:
            self.set_total(units, self.done)
        else:
            self.total = (self.total or 0.0) + units
            self._refresh()

    def part(self, name: str, total: float | None = None) -> None:
        """Start (or resume) the part ``name`` of the job; on a terminal each part has its own bar."""
        self._current_part = name
        if self._bar is not None and name not in self._parts:
            self._parts[name] = self._bar.add_task(f"  {name}", total=total)

    def update_part(self, name: str | None = None, advance: float = 0.0, completed: float | None = None,
                    total: float | None = None) -> None:
        """Move the bar of part ``name`` (default: the current part); no effect on the job's units or in plain mode."""
        task = self._parts.get(name or self._current_part or "")
        if self._bar is not None and task is not None:
            self._bar.update(task, advance=advance, completed=completed, total=total)

    def advance(self, amount: float = 1.0) -> None:
        """Count ``amount`` units of the job as done."""
        self.done += amount
        self._refresh()
        if self.plain and self.plain_every > 0 and self.total:
            mark = int(self.plain_every * self.done / self.total)
            if mark > self._last_mark:
                self._last_mark = mark
                self.milestone(f"{self.title}: {self.done:.0f}/{self.total:.0f}")

    def milestone(self, text: str) -> None:
        """One line for the log: ``text``, elapsed time and the job's ETA (flushed at once in plain mode)."""
        eta = self.eta_s()
        tail = f"[{format_seconds(self.elapsed_s())} elapsed" + (
            f", ETA {format_seconds(eta)}]" if eta is not None and self.done < (self.total or 0) else "]")
        if self._bar is not None:
            self._bar.console.print(f"{text} {tail}", highlight=False, soft_wrap=True, markup=False)
            return
        self.console.print(f"{text} {tail}", highlight=False, soft_wrap=True, markup=False)
        self.console.file.flush()

    def _refresh(self) -> None:
        if self._bar is None:
            return
        description = self.title + (f": {self._stage}" if self._stage else "")
        self._bar.update(self.task_id, description=description, total=self.total, completed=self.done)

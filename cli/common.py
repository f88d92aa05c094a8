"""What every command shares: one-line errors with a non-zero exit, a console, tables and progress bars."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from endocal.errors import EndoError, SettingError

console = Console(stderr=False, highlight=False)
err_console = Console(stderr=True, highlight=False)

F = TypeVar("F", bound=Callable[..., Any])


def handle_errors(fn: F) -> F:
    """Turn an ``EndoError`` into one red line on stderr and exit code 2 (no traceback for user mistakes)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except EndoError as err:
            err_console.print(f"[bold red]error:[/] {_in_flags(err)}", soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def _in_flags(err: EndoError) -> str:
    """The message as the user typed it: a library setting is named by its flag (``plot_sequence`` ->
    ``--plot-sequence``)."""
    if isinstance(err, SettingError):
        return f"--{err.setting.replace('_', '-')} {err.value!r} {err.problem}"
    return str(err)


def progress() -> Progress:
    """A progress bar with count, elapsed and remaining time (quiet when stdout is not a terminal)."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console, transient=False)


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> Table:
    """A summary table; floats are printed with 4 significant digits."""
    t = Table(title=title, title_justify="left")
    for c in columns:
        t.add_column(c)
    for row in rows:
        t.add_row(*[f"{v:.4g}" if isinstance(v, float) else str(v) for v in row])
    return t


def refuse_existing(paths: Iterable[Path], force: bool) -> None:
    """Stop before any work when an output exists and ``--force`` was not given."""
    existing = [str(p) for p in paths if p.exists()]
    if existing and not force:
        raise EndoError(f"{', '.join(existing)} exists; pass --force to overwrite it")


def stage_progress(bar: Progress) -> Callable[[str, int, int], None]:
    """A library ``progress(stage, done, total)`` callback drawing one bar per stage (total 0: unknown)."""
    tasks: dict[str, Any] = {}

    def on_progress(stage: str, done: int, total: int) -> None:
        if stage not in tasks:
            tasks[stage] = bar.add_task(stage, total=total or None)
        bar.update(tasks[stage], completed=done, total=max(total, done, 1) if total else None)

    return on_progress


def sequence_progress(bar: Progress) -> Callable[[str, int, int], None]:
    """A ``progress(sequence, done, total)`` callback: one bar per sequence and one over all frames."""
    tasks: dict[str, tuple[Any, int]] = {}

    def report(sequence: str, done: int, total: int) -> None:
        # The bars appear with the first report, i.e. only once the session passed its checks.
        if not tasks:
            tasks[""] = (bar.add_task("all frames", total=0), 0)
        overall = tasks[""][0]
        if sequence not in tasks:
            tasks[sequence] = (bar.add_task(sequence, total=total), 0)
            bar.update(overall, total=bar.tasks[overall].total + total)
        task, before = tasks[sequence]
        bar.update(task, completed=done, total=max(total, done))
        tasks[sequence] = (task, done)
        bar.update(overall, advance=done - before)

    return report


def single_bar_progress(bar: Progress, description: str) -> Callable[[str, int, int], None]:
    """A ``progress(stage, done, total)`` callback drawing one bar whose label follows the stage."""
    task = bar.add_task(description, total=None)

    def on_progress(stage: str, done: int, total: int) -> None:
        bar.update(task, description=stage, completed=done, total=total)

    return on_progress

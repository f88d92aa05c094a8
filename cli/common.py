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
from rich.text import Text

from endocal.errors import EndoError

# Markup off: messages carry user text (ids, paths, tool names) whose square brackets must print as they are.
console = Console(stderr=False, highlight=False, markup=False)
err_console = Console(stderr=True, highlight=False, markup=False)

F = TypeVar("F", bound=Callable[..., Any])


def handle_errors(fn: F | None = None, *, interrupted: str = "interrupted") -> Any:
    """Turn a failure the user can act on into one plain line on stderr and a non-zero exit (no traceback).

    ``EndoError`` exits 2; an ``OSError`` (disk full, read-only folder, permission, symlink loop), a file that is not
    UTF-8 and a symlink loop met while resolving a path exit 1; Ctrl-C exits 130 printing ``interrupted`` (what is
    kept and how to continue, where the command can continue). Use as ``@handle_errors`` or
    ``@handle_errors(interrupted="...")``.
    """
    if fn is None:
        return functools.partial(handle_errors, interrupted=interrupted)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from cli.failures import describe_failure

        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except KeyboardInterrupt:
            print_error(interrupted, label="")
            raise typer.Exit(130) from None
        except (EndoError, OSError, UnicodeError, RuntimeError) as err:
            described = describe_failure(err)
            if described is None:
                raise
            print_error(described[0])
            raise typer.Exit(described[1]) from None

    return wrapper


def print_error(message: str, label: str = "error: ") -> None:
    """One line on stderr: ``label`` in bold red, then ``message`` as plain text (square brackets stay literal)."""
    line = Text(label, style="bold red") + Text(plain(message))
    err_console.print(line, soft_wrap=True)


def plain(text: object) -> str:
    """``text`` as a printable string: bytes a terminal cannot take (undecodable file names) shown as escapes."""
    return str(text).encode("utf-8", "backslashreplace").decode("utf-8")


def progress() -> Progress:
    """A progress bar with count, elapsed and remaining time (quiet when stdout is not a terminal)."""
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False)


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> Table:
    """A summary table; floats are printed with 4 significant digits."""
    t = Table(title=Text(plain(title)), title_justify="left")
    for c in columns:
        t.add_column(Text(c))
    for row in rows:
        t.add_row(*[Text(f"{v:.4g}" if isinstance(v, float) else plain(v)) for v in row])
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

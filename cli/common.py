"""What every command shares: one-line errors with a non-zero exit, a console, tables and the progress of a job."""

from __future__ import annotations

import functools
import signal
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from endocal.errors import EndoError
from endocal.progress import JobProgress

# Markup off: messages carry user text (ids, paths, tool names) whose square brackets must print as they are.
# Not a terminal (a cluster job's log, a pipe): tables at their full width instead of wrapped at 80 columns.
PLAIN_WIDTH = 1000
console = Console(stderr=False, highlight=False, markup=False, width=None if sys.stdout.isatty() else PLAIN_WIDTH)
err_console = Console(stderr=True, highlight=False, markup=False, width=None if sys.stderr.isatty() else PLAIN_WIDTH)

F = TypeVar("F", bound=Callable[..., Any])


class Terminated(KeyboardInterrupt):
    """SIGTERM (a cluster's scheduler, ``kill``), raised in the main thread so that a command cleans up as on
    Ctrl-C: every ``except KeyboardInterrupt`` and ``finally`` runs."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


def stop_cleanly_on_sigterm() -> None:
    """Let SIGTERM stop a command as Ctrl-C does (``Terminated``), instead of killing it with its temporaries."""
    signal.signal(signal.SIGTERM, _raise_terminated)


def handle_errors(fn: F | None = None, *, interrupted: str | Callable[[dict[str, Any]], str] = "interrupted") -> Any:
    """Turn a failure the user can act on into one plain line on stderr and a non-zero exit (no traceback).

    ``EndoError`` exits 2; an ``OSError`` (disk full, read-only folder, permission, symlink loop), a file that is not
    UTF-8 and a symlink loop met while resolving a path exit 1; Ctrl-C exits 130 (SIGTERM 143) printing
    ``interrupted`` (what is kept and how to continue, where the command can continue; a function of the command's
    arguments where that depends on what the run got to). Use as ``@handle_errors`` or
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
        except KeyboardInterrupt as stop:
            print_error(interrupted if isinstance(interrupted, str) else interrupted(kwargs), label="")
            raise typer.Exit(143 if isinstance(stop, Terminated) else 130) from None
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


def job(title: str, total: float | None = None, plain: bool | None = None, plain_every: int = 0) -> JobProgress:
    """The progress of one long job on the console (``endocal.progress.JobProgress``)."""
    return JobProgress(title, console, total=total, plain=plain, plain_every=plain_every)


def rule(title: str = "", style: str = "") -> None:
    """A horizontal rule with an optional title: the console's width on a terminal, 80 columns in a log."""
    if console.is_terminal:
        console.rule(title, style=style or "rule.line")
    else:
        console.print(f"── {title} " + "─" * 60 if title else "─" * 80, style=style or None)


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> Table:
    """A summary table; floats are printed with 4 significant digits."""
    t = Table(title=Text(plain(title)), title_justify="left")
    for c in columns:
        t.add_column(Text(c))
    for row in rows:
        t.add_row(*[Text(f"{v:.4g}" if isinstance(v, float) else plain(v)) for v in row])
    return t


def refuse_existing(paths: Iterable[Path], force: bool, inputs: Iterable[Path | None] = ()) -> None:
    """Stop before any work when an output exists and ``--force`` was not given, when two outputs are one file, or
    when an output is one of the command's ``inputs`` or lies inside an input folder (``--force`` or not)."""
    paths = list(paths)
    resolved = [p.resolve() for p in paths]
    for i, path in enumerate(resolved):
        if path in resolved[:i]:
            raise EndoError(f"{paths[i]} is given for two outputs; choose another name for one of them")
    read = {p.resolve() for p in inputs if p is not None}
    for path, given in zip(resolved, paths, strict=True):
        if path.is_dir():
            raise EndoError(f"{given} is a folder; give the output a file name")
        if path in read:
            raise EndoError(f"{given} is an input of this command; write the output to another file")
        folder = next((f for f in read if f.is_dir() and path.is_relative_to(f)), None)
        if folder is not None:  # a report PNG written among a folder's images becomes one of them on the next run
            raise EndoError(f"{given} is inside the input folder {folder}; write the outputs outside it")
    existing = [str(p) for p in paths if p.exists()]
    if existing and not force:
        verb, them = ("exists", "it") if len(existing) == 1 else ("exist", "them")
        raise EndoError(f"{', '.join(existing)} {verb}; pass --force to overwrite {them}")


def stage_progress(bar: JobProgress, counted: str = "detecting corners") -> Callable[[str, int, int], None]:
    """A library ``progress(stage, done, total)`` callback for one job: the stage ``counted`` carries the job's
    units and ETA; another stage (the quick field-of-view pass before the corners) is only named."""

    def on_progress(stage: str, done: int, total: int) -> None:
        bar.stage("" if stage == counted else stage)
        if stage == counted:
            if bar.total is None and total:
                bar.set_total(total)
            bar.advance(done - bar.done)

    return on_progress


def sequence_progress(bar: JobProgress) -> Callable[[str, int, int], None]:
    """A ``progress(sequence, done, total)`` callback: a bar per sequence within one job over all frames, and one
    line per finished sequence in a log."""
    frames: dict[str, tuple[int, int]] = {}  # sequence -> (done, total) as last reported

    def report(sequence: str, done: int, total: int) -> None:
        # The bars appear with the first report, i.e. only once the session passed its checks.
        before, known = frames.get(sequence, (0, 0))
        if sequence not in frames:
            bar.part(sequence, total)
        bar.add_total(max(total, done) - known)
        bar.advance(done - before)
        bar.update_part(sequence, completed=done, total=max(total, done))
        frames[sequence] = (done, max(total, done))
        if done == total and before < done:
            bar.milestone(f"{sequence}: {done} frames")

    return report


def single_bar_progress(bar: JobProgress) -> Callable[[str, int, int], None]:
    """A ``progress(stage, done, total)`` callback over one job whose total may grow, labelled with the stage."""

    def on_progress(stage: str, done: int, total: int) -> None:
        if bar.total != total:
            bar.add_total(total - (bar.total or 0))
        bar.stage(stage)
        bar.advance(done - bar.done)

    return on_progress


def dataset_argument() -> Any:
    """The DATASET argument of the commands that read a built dataset (eval, export)."""
    return typer.Argument(..., help="dataset folder made by endo build-dataset (holds manifest.json)")


def method_options() -> dict[str, Any]:
    """The --policy and --baseline options of the commands that score or export methods (eval, export)."""
    return {"policy": typer.Option([], "--policy", help="policy checkpoint (repeatable)"),
            "baseline": typer.Option([], "--baseline", help="baseline to run: sfm-sift (needs endo[baselines])")}


def evaluation_options() -> dict[str, Any]:
    """How the methods run (eval, export): SfM's mapper, image size and threads, TUM matching, the policy's device
    and batch, and the challenge sequence of Table 1."""
    return {"mapper": typer.Option("global", help="SfM mapper: global (GLOMAP) | incremental"),
            "sfm_size": typer.Option("source", "--sfm-size", help="side (px) of SfM's undistorted frames: 'source' "
                                     "(the video's own resolution) or a number, e.g. 160 for the policy's shard "
                                     "frames"),
            "sfm_threads": typer.Option(1, "--sfm-threads", help="COLMAP threads for SfM: 1 gives the same result on "
                                        "every run; -1 uses every core (faster, but the result changes from run to "
                                        "run)"),
            "match": typer.Option("auto", help="match TUM stamps to frames by: auto | time | index"),
            "device": typer.Option("auto", "--device", help="where the policy runs: auto (cuda when available), "
                                   "cuda, cpu"),
            "batch": typer.Option(64, help="windows per pass of the policy's network (a policy that averages its "
                                  "rolls and mirrorings runs each window once per map in that pass)"),
            "challenge": typer.Option(None, help="sequence reported apart from the others in Table 1 (paper's "
                                      "breakdown)")}


def evaluation_config(policies: list[Path], *, steps: int, noise_draws: int, sfm_size_px: str, mapper: str,
                      device: str, **options: Any) -> Any:
    """The ``EvalConfig`` of the flags that ``window_options`` and ``evaluation_options`` declare (eval, export):
    ``--steps 0`` and ``--noise-draws 0`` are the checkpoint's own, ``--sfm-size`` parsed, the device checked where
    a policy will run on it."""
    from endotrain.eval.evaluate import EvalConfig

    return EvalConfig(steps=steps or None, noise_draws=noise_draws or None, sfm_size=sfm_size(sfm_size_px),
                      sfm_mapper=mapper, device=policy_device(device, policies), **options)


def sfm_size(text: str) -> int | None:
    """``--sfm-size``: None for ``source``, else a whole number of pixels (EndoError otherwise)."""
    from endocal.errors import EndoError

    if text == "source":
        return None
    if not text.isdigit():
        raise EndoError(f"--sfm-size {text!r} is neither 'source' nor a whole number of pixels")
    return int(text)


def policy_device(device: str, policies: list[Path]) -> str:
    """``device``, checked when a policy will run on it: an unknown or missing device is one error line, not a
    skipped policy."""
    if policies:
        from endotrain.train import resolve_device

        resolve_device(device)
    return device


def window_options(verb: str) -> dict[str, Any]:
    """The window and sampling options of the commands that score or export windows (eval, export)."""
    return {"split": typer.Option("test", help=f"dataset split to {verb}"),
            "w": typer.Option(8, "--w", help="window length in steps (paper: 8)"),
            "stride": typer.Option(1, help="stride between window starts"),
            "steps": typer.Option(0, help="DDIM inference steps of the policy (0: the checkpoint's own setting)"),
            "symmetries": typer.Option("auto", help="average the policy over the rolls and mirrors of each window "
                                       "that it trained with: auto (the checkpoint's [diffusion] "
                                       "average_symmetries; on in mid) | on | off"),
            "noise_draws": typer.Option(0, "--noise-draws",
                                        help="average each window's prediction over this many sampling noises (0: "
                                             "the checkpoint's own [diffusion] noise_draws, 1 in every preset)"),
            "seed": typer.Option(0, help="sampling seed of the policy")}

"""``endo build-dataset`` and ``endo dataset validate|info``: the anchored HDF5 dataset of a session."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cli.common import console, handle_errors, job, refuse_existing, sequence_progress, table

EXAMPLE = ("Example: endo build-dataset session/session.toml --camera camera.json --handeye handeye.json --out "
           "dataset")

if TYPE_CHECKING:
    from endocal.clock import ClockEstimate, ClockUnmeasured
    from endocal.dataset.build import BuildResult


def register(app: typer.Typer) -> None:
    """Add ``build-dataset`` and the ``dataset`` group (``validate``, ``info``) to the ``endo`` app."""
    app.command("build-dataset", epilog=EXAMPLE)(build_dataset_cmd)
    group = typer.Typer(help="Inspect a built dataset: validate it against its manifest, summarise its splits.",
                        no_args_is_help=True, rich_markup_mode=None)
    group.command("validate", epilog="Example: endo dataset validate dataset")(validate_cmd)
    group.command("info", epilog="Example: endo dataset info dataset --contact-sheet sheet.png")(info_cmd)
    app.add_typer(group, name="dataset")


@handle_errors(interrupted="interrupted; finished shards are kept, rerun to continue")
def build_dataset_cmd(
    session: Path = typer.Argument(..., help="session.toml (docs/artifacts.md)"),
    camera: Path = typer.Option(..., "--camera", help="camera.json from endo calib intrinsics"),
    handeye: Path = typer.Option(..., "--handeye", help="handeye.json from endo calib handeye"),
    out: Path = typer.Option(..., "--out", help="dataset folder (created; re-running resumes it)"),
    size: int = typer.Option(160, "--size", help="output image side in pixels"),
    horizon: int = typer.Option(8, "--horizon", help="action horizon k for windows and stats"),
    workers: int = typer.Option(1, "--workers", help="sequences built in parallel (processes)"),
    max_gap_s: float = typer.Option(0.05, "--max-gap", help="longest tracker gap (s) interpolated across (a tracker "
                                    "slower than 30 Hz gets 1.5 of its sample periods)"),
    smooth_ms: float = typer.Option(30.0, "--smooth-ms", help="sigma (ms) of the tracker-noise smoothing; 0 = off"),
    force: bool = typer.Option(False, "--force", help="rebuild every shard: also into a non-empty folder, or over "
                               "a dataset built with other settings (--size, --max-gap, --smooth-ms, --compression)"),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="leave broken sequences out instead of refusing"),
    compression: str = typer.Option("none", "--compression", help="image compression in the shards: none, lzf, gzip"),
    clock_check: bool = typer.Option(True, "--clock-check/--no-clock-check",
                                     help="re-estimate each sequence's clock offset from its own video"),
) -> None:
    """Decode, synchronise, undistort and anchor every sequence of a session into HDF5 shards + manifest.json.

    Every problem of the session is reported at once and nothing is built (with --skip-bad the broken sequences are
    left out instead); re-running finishes an interrupted build and keeps shards whose inputs are unchanged.
    """
    from endocal.dataset.build import BuildConfig, build_dataset
    from endocal.writable import check_writable

    check_writable(out)
    config = BuildConfig(size=size, horizon=horizon, max_gap_s=max_gap_s, smooth_s=smooth_ms / 1000.0,
                         workers=workers, force=force, skip_bad=skip_bad,
                         compression=None if compression == "none" else compression, clock_check=clock_check)
    with job("building the dataset") as bar:
        result = build_dataset(session, camera, handeye, out, config, progress=sequence_progress(bar))
    _print_summary(result, out)
    console.print(f"manifest: {result.manifest}")


def _print_summary(result: BuildResult, out: Path) -> None:
    """The build's per-sequence table (with each sequence's offset and its own, from its video), the sequences
    left out, and the clock warnings."""
    rows = [(s.sequence, s.split, s.status, s.frames, s.valid, f"{100.0 * s.valid / max(s.frames, 1):.1f}",
             s.windows, f"{1e3 * s.time_offset_s:.1f}", _clock_cell(s.clock), f"{s.seconds:.1f}")
            for s in result.sequences]
    console.print(table(f"dataset {out} ({result.seconds:.1f} s)", ["sequence", "split", "status", "frames",
                        "valid", "valid %", "windows", "offset ms", "own offset ms", "s"], rows))
    for seq, problem in result.skipped:
        console.print(f"skipped {seq}: {problem}", style="yellow")
    for warning in result.warnings:
        console.print(f"clock: {warning}", style="yellow")


def _clock_cell(clock: ClockEstimate | ClockUnmeasured | None) -> str:
    """A sequence's own clock offset (ms) with its uncertainty, or why there is none ("off": not checked)."""
    from endocal.clock import ClockUnmeasured

    if clock is None:
        return "off"
    if isinstance(clock, ClockUnmeasured):
        return clock.reason
    return f"{1e3 * clock.offset_s:.1f}±{1e3 * clock.std_s:.1f}"


@handle_errors
def validate_cmd(dataset: Path = typer.Argument(..., help="dataset folder with manifest.json")) -> None:
    """Check schema, shapes, hashes, anchoring and train-only stats of a built dataset; exit 1 on any problem."""
    from endocal.dataset.validate import validate_dataset

    report = validate_dataset(dataset)
    console.print(table(f"validate {dataset}", ["check", "passed"], sorted(report.checks.items())))
    for problem in report.problems:
        console.print(f"problem: {problem}", style="red")
    if not report.ok:
        raise typer.Exit(1)
    console.print("dataset is valid", style="green")


@handle_errors
def info_cmd(
    dataset: Path = typer.Argument(..., help="dataset folder with manifest.json"),
    contact_sheet: Path | None = typer.Option(None, "--contact-sheet",
                                              help="also write a grid of frames (.png, .jpg or .jpeg)"),
    realism: bool = typer.Option(True, "--realism/--no-realism", help="also print the realism table (SIFT on "
                                 "every frame: about 5 ms a frame)"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing contact sheet"),
) -> None:
    """Per-split table (sequences, frames, valid %, windows, texture and brightness ranges) and the realism table."""
    from endocal.dataset.info import check_sheet_path, dataset_info
    from endocal.dataset.info import contact_sheet as write_sheet
    from endocal.writable import check_writable

    if contact_sheet is not None:
        check_sheet_path(contact_sheet)
        refuse_existing([contact_sheet], force)
        check_writable(contact_sheet.parent, "--contact-sheet")
    rows = [(i.split, i.sequences, i.frames, f"{i.valid_percent:.1f}", i.windows,
             f"{i.texture_range[0]:.1f}-{i.texture_range[1]:.1f}",
             f"{i.brightness_range[0]:.1f}-{i.brightness_range[1]:.1f}") for i in dataset_info(dataset)]
    console.print(table(f"dataset {dataset}", ["split", "sequences", "frames", "valid %", "windows", "texture",
                                               "brightness"], rows))
    if realism:
        from endocal.dataset.info import dataset_realism
        from endocal.realism import realism_rows

        figures = dataset_realism(dataset)
        console.print(table("realism (issue 12 definitions, frames at 160 x 160) against real sinus endoscopy",
                            ["figure", *figures, "real"], realism_rows(list(figures.values()))))
    if contact_sheet is not None:
        console.print(f"contact sheet: {write_sheet(dataset, contact_sheet, force=force)}")

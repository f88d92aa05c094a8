"""``endo calib intrinsics``: camera intrinsics (and FOV circle) from a board video or image folder."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.text import Text

from cli.common import console, handle_errors, job, plain, refuse_existing, stage_progress, table

EXAMPLE = ("Example: endo calib intrinsics calib.mp4 --frame-times calib.frames.csv --board 9x6 --square 2.5 --out "
           "camera.json")

if TYPE_CHECKING:
    from rich.table import Table

    from endocal.intrinsics import RecordingCalibration


def register(calib_app: typer.Typer) -> None:
    """Add the ``intrinsics`` command to the ``endo calib`` group."""
    calib_app.command("intrinsics", epilog=EXAMPLE)(handle_errors(intrinsics))


def intrinsics(
    input_path: Path = typer.Argument(..., metavar="INPUT", help="Board video file, or a folder of images."),
    board: str = typer.Option("9x6", "--board", help="Checkerboard INNER corners COLSxROWS, or ChArUco e.g. "
                              "charuco:11x8:3.0:2.2:DICT_5X5_100 (squares, square mm, marker mm, dictionary; "
                              "append :legacy for a board in OpenCV's pre-4.6 layout)."),
    square: float | None = typer.Option(None, "--square", help="Checkerboard square side in mm."),
    out: Path = typer.Option(Path("camera.json"), "--out", help="camera.json to write."),
    model: str = typer.Option("pinhole", "--model", help="Lens model: pinhole, fisheye or auto."),
    max_views: int = typer.Option(40, "--max-views", help="Most views used in the calibration."),
    frame_times: Path | None = typer.Option(None, "--frame-times", help="Sidecar frame,time CSV of the video "
                                             "(not for a folder of images)."),
    fov: str = typer.Option("auto", "--fov", help="Field-of-view circle: auto, none, or cx,cy,radius (px)."),
    every: int = typer.Option(1, "--every", help="Detect the board in every N-th video frame (or image of a folder)."),
    opencv_yaml: Path | None = typer.Option(None, "--opencv-yaml", help="Also export OpenCV FileStorage YAML."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
) -> None:
    """Calibrate the endoscope's intrinsics from a board recording; writes camera.json and a report PNG."""
    from endocal.artifacts import atomic_paths
    from endocal.boards import board_dict, parse_board
    from endocal.errors import SettingError
    from endocal.intrinsics import calibrate_recording, parse_fov
    from endocal.intrinsics_plots import plot_intrinsics
    from endocal.writable import check_writable

    png = out.with_name(f"{out.stem}_report.png")
    outputs = [out, png] + ([opencv_yaml] if opencv_yaml is not None else [])
    refuse_existing(outputs, force, inputs=(input_path, frame_times))
    spec = parse_board(board, square)
    fov_circle = parse_fov(fov)
    if every < 1:
        raise SettingError("every", "frame step", every, "must be at least 1")
    for folder in {p.parent for p in outputs}:
        check_writable(folder)
    with job("detecting corners", plain_every=10) as bar:
        result = calibrate_recording(input_path, spec, model, max_views=max_views, frame_times=frame_times, every=every,
                                     fov=fov_circle, progress=stage_progress(bar), cache_beside=out)
    config = {"board": board_dict(spec), "model": model, "max_views": max_views, "fov": fov, "every": every}
    inputs = {"input": input_path} | ({"frame_times": frame_times} if frame_times is not None else {})
    # Both or neither: a failure in either write (interrupted while plotting, a full disk) replaces neither, so no
    # camera.json is left beside another run's picture, or alone for a rerun without --force to be refused by.
    with atomic_paths(png, out) as (png_part, out_part):
        plot_intrinsics(png_part, result, spec.object_points())
        result.camera.save(out_part, report=result.report.to_dict(), config=config, inputs=inputs, force=True)
    if opencv_yaml is not None:  # from the camera.json just written: the same file as endo export camera --to opencv
        from endocal.export.camera import export_camera

        export_camera(out, opencv_yaml, "opencv", force=True)
    console.print(_summary(result))
    for warning in result.report.warnings:
        console.print(Text("warning: ", style="bold yellow") + Text(plain(warning)))
    console.print(f"wrote {out} and {png}" + (f" and {opencv_yaml}" if opencv_yaml is not None else ""))


def _summary(result: RecordingCalibration) -> Table:
    camera, report = result.camera, result.report
    std = report.uncertainties

    def with_std(name: str, value: float) -> str:
        return f"{value:.2f} ± {std[name]:.2f}" if name in std else f"{value:.2f}"

    fov = camera.fov
    rows = [
        ("model", camera.model),
        ("image size", f"{camera.width} x {camera.height}"),
        ("fx (px)", with_std("fx", camera.fx)),
        ("fy (px)", with_std("fy", camera.fy)),
        ("cx (px)", with_std("cx", camera.cx)),
        ("cy (px)", with_std("cy", camera.cy)),
        ("dist", "[" + ", ".join(f"{d:.4g}" for d in camera.dist) + "]"),
        ("RMS (px)", f"{report.rms_px:.4f}"),
        ("views used / dropped", f"{len(report.views)} / {len(report.dropped)}"),
        ("board found in", f"{len(result.detections)} of {result.frames_seen} frames"),
        ("tilt spread (deg)", f"{report.tilt_spread_deg:.1f}"),
        ("FOV circle", "none" if fov is None else f"({fov.cx:.1f}, {fov.cy:.1f}) r {fov.radius:.1f}"),
        ("corners cover FOV / rim", f"{100 * report.coverage['fov']:.0f} % / {100 * report.coverage['rim']:.0f} %"),
    ]
    rows += [(f"held-out RMS {m} (px)", f"{v:.4f}") for m, v in report.heldout_rms_px.items()]
    return table("intrinsic calibration", ["quantity", "value"], rows)

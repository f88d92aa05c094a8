"""``endo calib intrinsics``: camera intrinsics (and FOV circle) from a checkerboard video or image folder."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cli.common import console, handle_errors, progress, table

if TYPE_CHECKING:
    from rich.table import Table

    from endocal.camera import CameraModel
    from endocal.intrinsics import RecordingCalibration


def register(calib_app: typer.Typer) -> None:
    """Add the ``intrinsics`` command to the ``endo calib`` group."""
    calib_app.command("intrinsics")(handle_errors(intrinsics))


def intrinsics(
    input_path: Path = typer.Argument(..., metavar="INPUT", help="Checkerboard video file, or a folder of images."),
    board: str = typer.Option("9x6", "--board", help="INNER corners of the board, COLSxROWS (OpenCV's patternSize)."),
    square: float = typer.Option(..., "--square", help="Square side in mm."),
    out: Path = typer.Option(Path("camera.json"), "--out", help="camera.json to write."),
    model: str = typer.Option("pinhole", "--model", help="Lens model: pinhole, fisheye or auto."),
    max_views: int = typer.Option(40, "--max-views", help="Most views used in the calibration."),
    frame_times: Path | None = typer.Option(None, "--frame-times", help="Sidecar frame,time CSV of the video."),
    fov: str = typer.Option("auto", "--fov", help="Field-of-view circle: auto, none, or cx,cy,radius (px)."),
    every: int = typer.Option(1, "--every", help="Detect the board in every N-th video frame."),
    opencv_yaml: Path | None = typer.Option(None, "--opencv-yaml", help="Also export OpenCV FileStorage YAML."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
) -> None:
    """Calibrate the endoscope's intrinsics from a checkerboard recording; writes camera.json and a report PNG."""
    from endocal.checkerboard import BoardSpec
    from endocal.errors import EndoError
    from endocal.intrinsics import calibrate_recording, parse_fov

    png = out.with_name(f"{out.stem}_report.png")
    outputs = [out, png] + ([opencv_yaml] if opencv_yaml is not None else [])
    existing = [str(p) for p in outputs if p.exists()]
    if existing and not force:
        raise EndoError(f"{', '.join(existing)} exists; pass --force to overwrite")
    if not input_path.exists():
        raise EndoError(f"{input_path} does not exist; give a checkerboard video or a folder of images")
    spec = BoardSpec.parse(board, square)
    fov_choice = parse_fov(fov)

    with progress() as bar:
        tasks: dict[str, int] = {}

        def on_progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=max(total, 1))
            bar.update(tasks[stage], completed=done, total=max(total, done, 1))

        result = calibrate_recording(input_path, spec, model, max_views=max_views, frame_times=frame_times,
                                     fov=fov_choice, every=every, progress=on_progress)

    camera, report = result.camera, result.report
    config = {"board": spec.to_dict(), "model": model, "max_views": max_views, "fov": fov, "every": every}
    inputs = {"input": input_path} if input_path.is_file() else {}
    if frame_times is not None:
        inputs["frame_times"] = frame_times
    _write_report_png(png, result)
    camera.save(out, report=report.to_dict(), config=config, inputs=inputs, force=True)
    if opencv_yaml is not None:
        _write_yaml(opencv_yaml, camera)
    console.print(_summary(result))
    console.print(f"wrote {out} and {png}" + (f" and {opencv_yaml}" if opencv_yaml is not None else ""))


def _write_yaml(path: Path, camera: CameraModel) -> None:
    from endocal.artifacts import atomic_path

    # FileStorage picks YAML / XML / JSON from the extension, so the temporary name keeps it.
    with atomic_path(path, suffix=f".part{path.suffix}") as tmp:
        camera.to_opencv_yaml(tmp)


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
    ]
    rows += [(f"held-out RMS {m} (px)", f"{v:.4f}") for m, v in report.heldout_rms_px.items()]
    return table("intrinsic calibration", ["quantity", "value"], rows)


def _write_report_png(path: Path, result: RecordingCalibration) -> None:
    """Per-view RMS bars (dropped views in red) and the image coverage of the used corners."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from endocal.artifacts import atomic_path

    camera, report = result.camera, result.report
    fig, (ax_err, ax_cov) = plt.subplots(1, 2, figsize=(12, 4.5))
    labels = [str(v) for v in report.views] + [str(d["view"]) for d in report.dropped]
    values = list(report.per_view_rms_px) + [d["rms_px"] for d in report.dropped]
    colours = ["tab:blue"] * len(report.views) + ["tab:red"] * len(report.dropped)
    ax_err.bar(range(len(values)), values, color=colours)
    ax_err.axhline(report.rms_px, color="k", lw=1, ls="--", label=f"overall {report.rms_px:.3f} px")
    ax_err.set_xticks(range(len(values)), labels, rotation=90, fontsize=6)
    ax_err.set_ylabel("view RMS (px)")
    ax_err.set_title(f"{camera.model}: {len(report.views)} views used, {len(report.dropped)} dropped (red)")
    ax_err.legend()
    used = {str(v) for v in report.views}
    for k in result.selected:
        det = result.detections[k]
        if str(det.name or det.index) in used:
            ax_cov.plot(det.corners[:, 0], det.corners[:, 1], ".", ms=2)
    if camera.fov is not None:
        ax_cov.add_patch(plt.Circle((camera.fov.cx, camera.fov.cy), camera.fov.radius, fill=False, color="k"))
    ax_cov.set_xlim(0, camera.width)
    ax_cov.set_ylim(camera.height, 0)
    ax_cov.set_aspect("equal")
    ax_cov.set_title("corner coverage of the image")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)

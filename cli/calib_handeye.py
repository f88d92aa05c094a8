"""``endo calib handeye``: hand-eye calibration and tracker-to-video clock offset."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cli.common import console, handle_errors, job, refuse_existing, stage_progress, table

EXAMPLE = ("Example: endo calib handeye calib.mp4 --frame-times calib.frames.csv --tracker tracker.csv --tool "
           "Endoscope --camera camera.json --board 9x6 --square 2.5 --out handeye.json")

if TYPE_CHECKING:
    from endocal.handeye import HandEyeResult
    from endocal.handeye_recording import RecordingHandEye
    from endocal.sync import CoarseOffset


def register(calib_app: typer.Typer) -> None:
    """Add the ``handeye`` command to the ``endo calib`` group."""
    calib_app.command("handeye", epilog=EXAMPLE)(handle_errors(handeye))


def _summary(result: HandEyeResult) -> None:
    rows = []
    for name, m in result.methods.items():
        rows.append([name + (" *" if name == result.method else ""), m["residual_rot_deg"], m["residual_trans_mm"],
                     m["rot_deg"], m["trans_mm"], "yes" if m["disagrees"] else ""])
    console.print(table("hand-eye methods (* chosen)", ["method", "rot resid (deg)", "trans resid (mm)",
                                                       "vs chosen (deg)", "vs chosen (mm)", "disagrees"], rows))
    if result.time_offset_std_s is not None:
        console.print(f"time offset (tracker = video + offset): {result.time_offset_s * 1e3:.2f} "
                      f"± {result.time_offset_std_s * 1e3:.2f} ms; reprojection RMS "
                      f"{result.residuals['rms_reprojection_px']:.3f} px")
    for f in result.flagged:
        what = (f"pair {f['index']}" if "index" in f else f"frame {f['frame']}" if "frame" in f
                else f.get("method"))
        console.print(f"flagged {what}: {f['reason']}")


def _inputs(**paths: Path | None) -> dict[str, Path]:
    return {name: path for name, path in paths.items() if path is not None}


def _video_mode(video: Path, tracker: Path, camera: Path, tool: str, reference_tool: str, board: str | None,
                square: float | None, frame_times: Path | None, offset_range: float, method: str,
                use_cache: bool, tracker_options: dict[str, object]) -> RecordingHandEye:
    """Hand-eye from a board video or image folder and its tracker log (``handeye_from_recording``)."""
    from endocal.handeye_recording import handeye_from_recording

    with job("detecting corners", plain_every=10) as bar:
        return handeye_from_recording(video, tracker, camera, tool=tool, reference_tool=reference_tool, board=board,
                                      square_mm=square, frame_times=frame_times, offset_range_s=offset_range,
                                      method=method, use_cache=use_cache, tracker_options=tracker_options,
                                      progress=stage_progress(bar))


def _solve(video: Path | None, tracker: Path | None, camera: Path | None, marker_poses: Path | None,
           board_poses: Path | None, board_marker_poses: Path | None, tool: str, reference_tool: str,
           board: str | None, square: float | None, frame_times: Path | None, offset_range: float,
           method: str, use_cache: bool,
           tracker_options: dict[str, object]) -> tuple[HandEyeResult, CoarseOffset | None, dict[str, Path], dict]:
    """The mode the flags ask for (pose files, or a video with its tracker log): result, offset curve, inputs and
    the board used."""
    from endocal.errors import EndoError
    from endocal.handeye import solve_pose_files

    coarse = None
    if marker_poses is not None or board_poses is not None:
        if marker_poses is None or board_poses is None:
            raise EndoError("pose-file mode needs both --marker-poses and --board-poses")
        if video is not None or tracker is not None:
            raise EndoError("give a video with --tracker, or --marker-poses and --board-poses, not both")
        result = solve_pose_files(marker_poses, board_poses, board_marker_poses, method)
        inputs = _inputs(marker_poses=marker_poses, board_poses=board_poses, board_marker_poses=board_marker_poses)
        return result, coarse, inputs, {}
    if video is None or tracker is None or camera is None:
        raise EndoError("give a video with --tracker and --camera, or --marker-poses and --board-poses")
    run = _video_mode(video, tracker, camera, tool, reference_tool, board, square, frame_times, offset_range, method,
                      use_cache, tracker_options)
    inputs = _inputs(video=video, tracker=tracker, camera=camera, frame_times=frame_times)
    return run.result, run.coarse, inputs, {"board": run.board.text, "square_mm": run.board.square_mm}


def handeye(
    video: Path = typer.Argument(None, help="board video or image folder (video + tracker log mode)"),
    tracker: Path = typer.Option(None, "--tracker", help="tracker log (NDI Track / CAPI CSV, PLUS .igs.mha ...)"),
    tool: str = typer.Option("Endoscope", "--tool", help="tool on the endoscope (short name or full label)"),
    reference_tool: str = typer.Option("", "--reference-tool", help="optional reference tool"),
    camera: Path = typer.Option(None, "--camera", help="camera.json from endo calib intrinsics"),
    board: str = typer.Option(None, "--board", help="board (default: camera.json's; must agree with it): inner "
                              "corners COLSxROWS or charuco:SQUARESxSQUARES:SQUARE_MM:MARKER_MM:DICT[:legacy]"),
    square: float = typer.Option(None, "--square", help="checkerboard square size (mm; default: camera.json's)"),
    frame_times: Path = typer.Option(None, "--frame-times", help="sidecar frame,time CSV (capture clock); required "
                                     "for an image folder (row k: the k-th image by name)"),
    offset_range: float = typer.Option(2.0, "--offset-range", help="clock offset search range +- (s)"),
    tracker_format: str = typer.Option("auto", "--tracker-format", help="the tracker log's format: auto, ndi_track, "
                                       "ndi_capi, plus, csv (generic, with --columns) or tum"),
    columns: str = typer.Option(None, "--columns", help="a csv log's column order, e.g. \"t tx ty tz qw qx qy qz\" "
                                "(names: t tx ty tz qw qx qy qz status frame rms, _ to skip one; docs/formats.md)"),
    position_scale: float = typer.Option(None, "--position-scale", help="a csv or tum log's positions to mm (1000 "
                                         "for metres; default 1, tum's 1000)"),
    time_scale: float = typer.Option(None, "--time-scale", help="a csv or tum log's times to s (1e-9 for ns)"),
    tracker_rate: float = typer.Option(None, "--tracker-rate", help="the tracker's rate (Hz) for an NDI log timed by "
                                       "its frame counter (no Time column, standard CAPI); default 60"),
    marker_poses: Path = typer.Option(None, "--marker-poses", help="T_tracker_marker, one 4x4 per line"),
    board_poses: Path = typer.Option(None, "--board-poses", help="T_camera_board, one 4x4 per line"),
    board_marker_poses: Path = typer.Option(None, "--board-marker-poses",
                                            help="T_tracker_boardmarker for a tracked board, one 4x4 per line"),
    method: str = typer.Option("auto", "--method", help="auto or tsai/park/horaud/andreff/daniilidis/shah/li"),
    out: Path = typer.Option(Path("handeye.json"), "--out", help="output handeye.json"),
    no_cache: bool = typer.Option(False, "--no-cache", help="detect corners again (not from camera.json's cache)"),
    force: bool = typer.Option(False, "--force", help="overwrite existing outputs"),
) -> None:
    """Hand-eye T_marker_camera (and clock offset) from a board video or image folder + tracker log, or from pose
    files."""
    import math

    from endocal.artifacts import atomic_paths
    from endocal.errors import EndoError, SettingError
    from endocal.handeye import check_method
    from endocal.handeye_plots import plot_handeye
    from endocal.tracking.read import format_key_problems, format_options
    from endocal.writable import check_writable

    check_method(method)
    flags = {"format": "--tracker-format", "rate_hz": "--tracker-rate"}
    given = {"columns": columns, "position_scale": position_scale, "time_scale": time_scale, "rate_hz": tracker_rate}
    problems = format_key_problems(tracker_format, given,
                                   lambda key: flags.get(key, "--" + key.replace("_", "-")))
    if problems:
        raise EndoError("; ".join(problems))
    tracker_options = format_options(tracker_format, columns or "", position_scale,
                                     1.0 if time_scale is None else time_scale, tracker_rate)
    if not (math.isfinite(offset_range) and 0 < offset_range <= 60):
        raise SettingError("offset_range", "clock offset search range", offset_range,
                           "must be above 0 and at most 60 s")
    png = out.with_suffix(".png")
    refuse_existing((out, png), force, inputs=(video, tracker, camera, frame_times, marker_poses, board_poses,
                                                board_marker_poses))
    check_writable(out.parent)
    result, coarse, inputs, board_used = _solve(video, tracker, camera, marker_poses, board_poses, board_marker_poses,
                                                tool, reference_tool, board, square, frame_times, offset_range, method,
                                                not no_cache, tracker_options)
    config = {"tool": tool, "reference_tool": reference_tool, **board_used, "offset_range_s": offset_range,
              "method": method, "tracker_rate_hz": tracker_rate,
              "tracker_format": {k: v for k, v in tracker_options.items() if k != "rate_hz"}}
    # Both or neither: a failure in either write (interrupted while plotting, a full disk) replaces neither, so the
    # new picture never stands beside an earlier handeye.json.
    with atomic_paths(png, out) as (png_part, out_part):
        plot_handeye(png_part, result, coarse)
        result.save(out_part, config=config, inputs=inputs, force=True)
    _summary(result)
    console.print(f"wrote {out} and {png}")

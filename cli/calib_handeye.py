"""``endo calib handeye``: hand-eye calibration and tracker-to-video clock offset."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cli.common import console, handle_errors, table

if TYPE_CHECKING:
    from endocal.handeye import HandEyeResult
    from endocal.sync import CoarseOffset


def _plot(path: Path, result: HandEyeResult, coarse: CoarseOffset | None) -> None:
    """PNG: per-pair residuals (and reprojection RMS) plus the offset's correlation curve when there is one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from endocal.artifacts import atomic_path

    n_axes = 2 if coarse is None else 3
    fig, axes = plt.subplots(1, n_axes, figsize=(5 * n_axes, 3.6))
    res = result.residuals
    rot = np.asarray(res["rotation_deg"], dtype=float)
    trans = np.asarray(res["translation_mm"], dtype=float)
    axes[0].bar(np.arange(rot.size), rot, color="tab:blue")
    axes[0].set(title="rotation residual per pair", xlabel="pair", ylabel="deg")
    axes[1].bar(np.arange(trans.size), trans, color="tab:orange")
    axes[1].set(title="translation residual per pair", xlabel="pair", ylabel="mm")
    if coarse is not None:
        axes[2].plot(coarse.lags_s * 1e3, coarse.correlation, lw=1)
        axes[2].axvline(result.time_offset_s * 1e3, color="tab:red", ls="--",
                        label=f"refined {result.time_offset_s * 1e3:.1f} ms")
        axes[2].set(title="angular-speed correlation", xlabel="offset (ms)", ylabel="correlation")
        axes[2].legend()
    fig.tight_layout()
    with atomic_path(path, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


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
        console.print(f"flagged {'pair ' + str(f['index']) if 'index' in f else f.get('method')}: {f['reason']}")


def _video_mode(video: Path, tracker: Path, tool: str, reference_tool: str | None, camera_path: Path, board: str,
                square: float, frame_times: Path | None, offset_range: float,
                method: str) -> tuple[HandEyeResult, CoarseOffset]:
    import numpy as np

    from cli.common import progress
    from endocal.camera import CameraModel
    from endocal.checkerboard import BoardSpec, detect_corners
    from endocal.errors import EndoError
    from endocal.handeye import calibrate_from_detections
    from endocal.tracking import read_tracker
    from endocal.video import VideoReader

    spec = BoardSpec.parse(board, square)
    if not spec.orientation_unique:
        raise EndoError(f"a {board} board looks the same after a half turn, so its pose flips between frames; "
                        "hand-eye needs a board whose inner-corner counts are one odd and one even (e.g. 9x6)")
    camera = CameraModel.load(camera_path)
    stream = read_tracker(tracker, tool=tool, reference_tool=reference_tool or None)
    stream = next(iter(stream.values()))
    reader = VideoReader(video, frame_times=frame_times)
    times, corners = [], []
    with progress() as bar:
        task = bar.add_task("detecting corners", total=None)
        for _, time_s, frame in reader:
            found = detect_corners(frame, spec, camera.fov)
            if found is not None:
                times.append(time_s)
                corners.append(found)
            bar.advance(task)
    return calibrate_from_detections(np.asarray(times), np.asarray(corners), spec.object_points(), camera, stream,
                                     offset_range_s=offset_range, method=method)


def register(calib_app: typer.Typer) -> None:
    """Add the ``handeye`` command to the ``endo calib`` group."""

    @calib_app.command("handeye")
    @handle_errors
    def handeye(
        video: Path = typer.Argument(None, help="checkerboard video (video + tracker log mode)"),
        tracker: Path = typer.Option(None, "--tracker", help="tracker log (NDI Track / CAPI CSV, PLUS .igs.mha ...)"),
        tool: str = typer.Option("Endoscope", "--tool", help="tool on the endoscope (short name or full label)"),
        reference_tool: str = typer.Option("", "--reference-tool", help="optional reference tool"),
        camera: Path = typer.Option(None, "--camera", help="camera.json from endo calib intrinsics"),
        board: str = typer.Option("9x6", "--board", help="inner corners COLSxROWS"),
        square: float = typer.Option(2.5, "--square", help="square size (mm)"),
        frame_times: Path = typer.Option(None, "--frame-times", help="sidecar frame,time CSV (capture clock)"),
        offset_range: float = typer.Option(2.0, "--offset-range", help="clock offset search range +- (s)"),
        marker_poses: Path = typer.Option(None, "--marker-poses", help="T_tracker_marker, one 4x4 per line"),
        board_poses: Path = typer.Option(None, "--board-poses", help="T_camera_board, one 4x4 per line"),
        board_marker_poses: Path = typer.Option(None, "--board-marker-poses",
                                                help="T_tracker_boardmarker for a tracked board, one 4x4 per line"),
        method: str = typer.Option("auto", "--method", help="auto or tsai/park/horaud/andreff/daniilidis/shah/li"),
        out: Path = typer.Option(Path("handeye.json"), "--out", help="output handeye.json"),
        force: bool = typer.Option(False, "--force", help="overwrite existing outputs"),
    ) -> None:
        """Hand-eye T_marker_camera (and clock offset) from a checkerboard video + tracker log, or from pose files."""
        from endocal.errors import EndoError
        from endocal.handeye import METHODS, read_pose_lines, solve_handeye

        if method != "auto" and method not in METHODS:
            raise EndoError(f"unknown hand-eye method {method!r}; choose auto or one of {', '.join(METHODS)}")
        png = out.with_suffix(".png")
        for path in (out, png):
            if path.exists() and not force:
                raise EndoError(f"{path} exists; pass --force to overwrite it")
        coarse = None
        inputs: dict[str, Path] = {}
        if marker_poses is not None or board_poses is not None:
            if marker_poses is None or board_poses is None:
                raise EndoError("pose-file mode needs both --marker-poses and --board-poses")
            if video is not None or tracker is not None:
                raise EndoError("give a video with --tracker, or --marker-poses and --board-poses, not both")
            T_tracker_marker = read_pose_lines(marker_poses)
            T_camera_board = read_pose_lines(board_poses)
            T_tracker_boardmarker = None if board_marker_poses is None else read_pose_lines(board_marker_poses)
            counts = {len(T_tracker_marker), len(T_camera_board)} | (
                set() if T_tracker_boardmarker is None else {len(T_tracker_boardmarker)})
            if len(counts) != 1:
                raise EndoError(f"pose files hold different numbers of poses {sorted(counts)}; lines pair by order")
            result = solve_handeye(T_tracker_marker, T_camera_board, method=method,
                                   T_tracker_boardmarker=T_tracker_boardmarker)
            inputs = {"marker_poses": marker_poses, "board_poses": board_poses}
            if board_marker_poses is not None:
                inputs["board_marker_poses"] = board_marker_poses
        else:
            if video is None or tracker is None or camera is None:
                raise EndoError("give a video with --tracker and --camera, or --marker-poses and --board-poses")
            result, coarse = _video_mode(video, tracker, tool, reference_tool, camera, board, square, frame_times,
                                         offset_range, method)
            inputs = {"video": video, "tracker": tracker, "camera": camera}
            if frame_times is not None:
                inputs["frame_times"] = frame_times
        config = {"tool": tool, "reference_tool": reference_tool, "board": board, "square_mm": square,
                  "offset_range_s": offset_range, "method": method}
        result.save(out, config=config, inputs=inputs, force=True)
        _plot(png, result, coarse)
        _summary(result)
        console.print(f"wrote {out} and {png}")

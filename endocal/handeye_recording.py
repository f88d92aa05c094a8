"""Hand-eye and clock offset from a board recording (video, or image folder with frame times) and a tracker log.

The board is the one camera.json was calibrated with (``endocal.boards.resolve_board``); the corner detections are
shared with intrinsics through the cache beside camera.json (``endocal.detections``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.boards import Board, describe, resolve_board
from endocal.errors import EndoError

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

    from endocal.camera import CameraModel
    from endocal.handeye import HandEyeResult
    from endocal.sync import CoarseOffset


@dataclass
class RecordingHandEye:
    """A hand-eye from a recording: the result, the offset's correlation curve, the board, and whether the corner
    detections came from the cache."""

    result: HandEyeResult
    coarse: CoarseOffset
    board: Board
    from_cache: bool


def handeye_from_recording(source: str | os.PathLike, tracker: str | os.PathLike, camera_json: str | os.PathLike, *,
                           tool: str, reference_tool: str | None = None, board: str | None = None,
                           square_mm: float | None = None, frame_times: str | os.PathLike | None = None,
                           offset_range_s: float = 2.0, method: str = "auto", use_cache: bool = True,
                           tracker_options: Mapping[str, Any] | None = None,
                           progress: Callable[[str, int, int], None] | None = None) -> RecordingHandEye:
    """``endocal.handeye.calibrate_from_detections`` on the board corners of every frame of ``source``.

    ``source`` is a video, or a folder of images in name order whose capture times are row k of ``frame_times``
    (required then). ``board``/``square_mm`` may only confirm the board stored in camera.json. With ``use_cache``
    the corner detections are read from (or written to) the cache beside camera.json. ``tracker_options`` are
    ``read_tracker``'s keywords for the log (``endocal.tracking.read.format_options``: its format, a generic log's
    columns and units, an NDI log's rate). ``progress(stage, done, total)`` follows the detection (total 0:
    unknown).
    """
    from endocal.camera import CameraModel
    from endocal.detections import detect_recording
    from endocal.handeye import calibrate_from_detections
    from endocal.tracking import read_tracker
    from endocal.video import open_video

    spec = resolve_board(camera_json, board, square_mm)
    if not spec.orientation_unique:
        raise EndoError(f"a {describe(spec)} looks the same after a half turn, so its pose flips between frames; "
                        "hand-eye needs a board whose inner-corner counts are one odd and one even (e.g. 9x6), or a "
                        "ChArUco board")
    source = Path(source)
    if source.is_dir() and frame_times is None:
        raise EndoError(f"{source} is a folder of images: give its frame-times file, a frame,time CSV with one "
                        "capture time per image in name order")
    camera = CameraModel.load(camera_json)
    # A wrong camera.json or frame-times file is said before minutes of corner detection, not after.
    if source.is_dir():
        from endocal.checkerboard import list_images
        from endocal.video import read_frame_times

        images, rows = len(list_images(source)), len(read_frame_times(frame_times)[1])
        if rows != images:
            raise EndoError(f"{frame_times} lists {rows} frames, the folder {source} has {images} images; give the "
                            "frame-times file of this folder (one row per image, in name order)")
    else:
        _check_size(open_video(source, frame_times).size, camera, source, camera_json)
    streams = read_tracker(tracker, tool=tool, reference_tool=reference_tool or None, **(tracker_options or {}))
    stream = next(iter(streams.values()))
    found = detect_recording(source, spec, camera.fov, frame_times=frame_times,
                             cache_beside=camera_json if use_cache else None,
                             progress=None if progress is None else (
                                 lambda done, total: progress("detecting corners", done, total)))
    _check_size(found.image_size, camera, source, camera_json)
    dets = found.detections
    times = np.array([d.time_s for d in dets])
    result, coarse = calibrate_from_detections(times, [d.corners for d in dets],
                                               [spec.object_points(d.corner_ids) for d in dets], camera, stream,
                                               offset_range_s=offset_range_s, method=method)
    return RecordingHandEye(result, coarse, spec, found.from_cache)


def _check_size(size: tuple[int, int], camera: CameraModel, source: Path, camera_json: str | os.PathLike) -> None:
    """Refuse a recording whose frames are not the size camera.json was calibrated on."""
    if tuple(size) != tuple(camera.image_size):
        raise EndoError(f"{source} is {size[0]}x{size[1]} but {camera_json} was calibrated on {camera.width}x"
                        f"{camera.height} images; give the camera.json of this endoscope")

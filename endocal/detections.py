"""Board detections of a whole recording (a video or a folder of images), cached beside camera.json.

Corner detection is half the cost of a hand-eye calibration and intrinsics has already done it on the same video,
so detections are kept in ``<camera stem>.corners-<key>.npz`` beside camera.json. The key is the SHA-256 of the
recording's bytes (every image's, for a folder), the board definition and the detector settings (FOV circle,
frame step, detector version); the file carries its schema version and key and is written atomically. A file
whose key or version does not match is ignored and rewritten. Frame times are not part of the key: the cache holds
frame indices, and times come from the frame-times file given now (or the container times it recorded).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endocal.boards import Board, board_dict
from endocal.camera import FovCircle
from endocal.checkerboard import Detection
from endocal.errors import EndoError

CACHE_SCHEMA = "endo.corners"
CACHE_SCHEMA_VERSION = 1
# Bump when a detector change moves corners or changes the views detected, so older caches are not reused (2: the
# frame step applies to a folder of images too; 3: a detection with a corner off its neighbours' grid is rejected;
# 4: ChArUco corners need two detected markers). OpenCV's version is in the key as well: its detectors change between
# releases (before 4.14 ChArUco corners came out half a pixel off).
DETECTOR_VERSION = 4
ProgressFn = Callable[[int, int], None]


@dataclass
class RecordingDetections:
    """The detections of one recording: frames seen, image size (w, h), and whether they came from the cache."""

    detections: list[Detection]
    frames_seen: int
    image_size: tuple[int, int]
    from_cache: bool


def source_sha256(source: str | os.PathLike) -> str:
    """SHA-256 of a video file, or of a folder's images (each name and its bytes' SHA-256, in name order)."""
    from endocal.artifacts import sha256_file
    from endocal.checkerboard import list_images

    source = Path(source)
    if not source.is_dir():
        return sha256_file(source)
    h = hashlib.sha256()
    for path in list_images(source):
        h.update(f"{path.name}\0{sha256_file(path)}\n".encode())
    return h.hexdigest()


def cache_key(source_sha: str, board: Board, fov: FovCircle | None, every: int) -> tuple[str, dict[str, Any]]:
    """``(hex key, settings)``: SHA-256 of the recording's hash, the board, the detector settings and OpenCV's
    version."""
    import cv2

    settings = {"source_sha256": source_sha, "board": board_dict(board), "every": int(every),
                "fov": None if fov is None else [round(fov.cx, 6), round(fov.cy, 6), round(fov.radius, 6)],
                "detector_version": DETECTOR_VERSION, "opencv": cv2.__version__}
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest(), settings


def cache_path(camera_json: str | os.PathLike, key: str) -> Path:
    """The cache file for ``key`` beside ``camera_json``."""
    camera_json = Path(camera_json)
    return camera_json.with_name(f"{camera_json.stem}.corners-{key[:16]}.npz")


def save_cache(path: str | os.PathLike, key: str, settings: dict[str, Any], found: RecordingDetections,
               time_source: str) -> Path:
    """Write detections atomically (npz: header JSON, then the corners of every view concatenated)."""
    from endocal.artifacts import atomic_path

    dets = found.detections
    meta = {"schema": CACHE_SCHEMA, "schema_version": CACHE_SCHEMA_VERSION, "key": key, "config": settings,
            "frames_seen": found.frames_seen, "image_size": list(found.image_size), "time_source": time_source}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), index=np.array([d.index for d in dets], np.int64),
                 time_s=np.array([d.time_s for d in dets], np.float64),
                 sharpness=np.array([d.sharpness for d in dets], np.float64),
                 names=np.array([d.name for d in dets], dtype=str),
                 counts=np.array([len(d.corners) for d in dets], np.int64),
                 ids=np.concatenate([d.corner_ids for d in dets]).astype(np.int64) if dets else np.zeros(0, np.int64),
                 corners=np.concatenate([d.corners for d in dets]).astype(np.float32) if dets else np.zeros((0, 2)))
    return Path(path)


def load_cache(path: str | os.PathLike, key: str) -> tuple[RecordingDetections, str] | None:
    """``(detections, time source)`` from a cache file, or None when it is missing, unreadable or for another key."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if (meta.get("schema") != CACHE_SCHEMA or meta.get("schema_version") != CACHE_SCHEMA_VERSION
                    or meta.get("key") != key):
                return None
            split = np.cumsum(z["counts"])[:-1]
            ids, corners = np.split(z["ids"], split), np.split(z["corners"], split)
            dets = [Detection(int(i), float(t), c, float(s), str(n), d) for i, t, c, s, n, d in
                    zip(z["index"], z["time_s"], corners, z["sharpness"], z["names"], ids, strict=True)
                    ] if z["counts"].size else []
            found = RecordingDetections(dets, int(meta["frames_seen"]), tuple(meta["image_size"]), True)
            return found, str(meta["time_source"])
    except Exception:  # a damaged cache (a truncated zip, bad JSON, wrong types) means detecting again
        return None


def _detect(source: Path, board: Board, fov: FovCircle | None, frame_times: str | os.PathLike | None, every: int,
            progress: ProgressFn) -> RecordingDetections:
    from endocal.checkerboard import detect_in_images, detect_in_video, list_images
    from endocal.video import open_video

    if source.is_dir():
        paths = list_images(source)
        dets, size = detect_in_images(paths, board, fov, lambda i: progress(i + 1, len(paths)), every=every)
        return RecordingDetections(dets, len(paths), size, False)
    reader = open_video(source, frame_times)
    total = len(reader) if frame_times is not None else reader.frame_count_hint
    dets = detect_in_video(reader, board, fov, lambda i: progress(i + 1, total), every=every)
    return RecordingDetections(dets, len(reader), reader.size, False)


def _with_times(found: RecordingDetections, frame_times: str | os.PathLike | None) -> RecordingDetections:
    """The detections with their times from ``frame_times`` (row k: frame k), when given."""
    from dataclasses import replace

    from endocal.video import read_frame_times

    if frame_times is None:
        return found
    frames, times = read_frame_times(frame_times)
    if len(times) != found.frames_seen or not np.array_equal(frames, np.arange(len(frames))):
        raise EndoError(f"{frame_times} lists {len(times)} frames, the recording has {found.frames_seen}; give the "
                        "frame-times file of this recording (frames 0, 1, 2, ... without gaps)")
    found.detections = [replace(d, time_s=float(times[d.index])) for d in found.detections]
    return found


def detect_recording(source: str | os.PathLike, board: Board, fov: FovCircle | None, *,
                     frame_times: str | os.PathLike | None = None, every: int = 1,
                     cache_beside: str | os.PathLike | None = None,
                     progress: ProgressFn | None = None) -> RecordingDetections:
    """Detect ``board`` in every ``every``-th frame of a video, or in every image of a folder (in name order).

    With ``cache_beside`` (a camera.json path) the detections are read from, or else written to, the cache file
    beside it (``cache_key``). Times: from ``frame_times`` (row k is frame k) when given, else the container's
    (NaN for images). ``progress(done, total)`` is called per frame detected (not on a cache hit).
    """
    source = Path(source)
    if not source.exists():
        raise EndoError(f"{source} does not exist; give a board video or a folder of images")
    report = progress if progress is not None else (lambda done, total: None)
    time_source = "frame_times" if frame_times is not None or source.is_dir() else "container"
    if cache_beside is None:
        return _with_times(_detect(source, board, fov, frame_times, every, report), frame_times)
    key, settings = cache_key(source_sha256(source), board, fov, every)
    path = cache_path(cache_beside, key)
    cached = load_cache(path, key)
    # Cached frame-times times can stand in for container times only if there were none to begin with.
    if cached is not None and (frame_times is not None or cached[1] == time_source):
        return _with_times(cached[0], frame_times)
    found = _detect(source, board, fov, frame_times, every, report)
    try:
        save_cache(path, key, settings, found, time_source)
    except OSError as err:  # the cache only saves time: a folder it cannot be written in must not lose the result
        warnings.warn(f"corner detections not cached beside {cache_beside} ({err.strerror or err}); a rerun "
                      "detects them again", stacklevel=2)
    return _with_times(found, frame_times)

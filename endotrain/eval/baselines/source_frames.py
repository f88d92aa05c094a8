"""The images the SfM baseline runs on: the sequence's undistorted source video at its own resolution.

A researcher runs SfM on the full-resolution undistorted video, not on the 160x160 policy thumbnails: the source
frames are undistorted into the same FOV-cropped pinhole view the shards hold (``endocal.camera.undistort_maps``,
the same ray angles), only at the FOV circle's own pixel size. The shard frames stay an option (``size`` equal to
the shard size), and the fallback when the source video is not where the manifest says.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endocal.errors import EndoError

SOURCE_FRAMES = "source_frames.npy"  # the decoded, undistorted frames' memmap in the SfM work folder


@dataclass
class SfMImages:
    """Frames for SfM: ``images`` (N, S, S, 3) uint8 RGB (an array or a disk-backed memmap), FOV ``mask`` (S, S),
    pinhole ``K`` of the images, and ``source`` saying where they came from (for the report)."""

    images: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    source: str


def source_size(camera: Any) -> int:
    """Side (px) of the undistorted square that keeps the source's resolution: the FOV circle's diameter."""
    fov = camera.fov
    radius = fov.radius if fov is not None else 0.5 * min(camera.width, camera.height)
    return int(round(2.0 * radius))


def _session_entry(manifest: dict[str, Any], dataset: Path, sequence: str) -> Any:
    """The session.toml entry of ``sequence`` (paths resolved), from the session the manifest was built from."""
    from endocal.dataset.session import load_session

    recorded = Path(manifest.get("inputs", {}).get("session", {}).get("path", ""))
    candidates = [recorded] if recorded.is_absolute() else [dataset / recorded, Path.cwd() / recorded]
    session_path = next((p for p in candidates if p.is_file()), None)
    if session_path is None:
        raise EndoError(f"the session the dataset was built from ({recorded}) is not found")
    entries = {e.id: e for e in load_session(session_path, strict=False).sequences}
    if sequence not in entries:
        raise EndoError(f"sequence {sequence} is not in {session_path}")
    return entries[sequence]


def _check_video_hash(entry: Any, shard_attrs: dict[str, Any]) -> None:
    """Refuse a source video that is not the one the shard was built from (SHA-256 in the shard's attrs)."""
    from endocal.artifacts import sha256_file

    recorded = json.loads(shard_attrs.get("inputs_sha256", "{}")).get("video")
    if recorded and sha256_file(entry.video) != recorded:
        raise EndoError(f"{entry.video} is not the video the shard was built from (SHA-256 differs)")


def undistorted_source(manifest: dict[str, Any], dataset: Path, sequence: str, shard_attrs: dict[str, Any],
                       frames: int, size: int | None, workdir: Path) -> SfMImages:
    """Decode ``sequence``'s source video and undistort every frame to ``size`` px (None: the source resolution).

    The frames go to a memmap under ``workdir``, so a long 1080p sequence does not need to fit in memory. Raises
    EndoError when the video is missing, changed, or has another frame count than the shard.
    """
    import cv2

    from endocal.camera import CameraModel, undistort_maps
    from endocal.video import open_video

    cam_doc = manifest.get("camera") or {}
    camera = CameraModel.from_dict(cam_doc.get("camera", cam_doc))
    entry = _session_entry(manifest, dataset, sequence)
    if not Path(entry.video).is_file():
        raise EndoError(f"source video {entry.video} is not found")
    _check_video_hash(entry, shard_attrs)
    side = size or source_size(camera)
    maps = undistort_maps(camera, side)
    root = Path(workdir)
    root.mkdir(parents=True, exist_ok=True)
    images = np.lib.format.open_memmap(os.fspath(root / SOURCE_FRAMES), mode="w+", dtype=np.uint8,
                                       shape=(frames, side, side, 3))
    decoded = 0
    for index, _time_s, frame_bgr in open_video(entry.video, entry.frame_times):
        if index >= frames:
            break
        images[index] = cv2.cvtColor(maps.apply(frame_bgr), cv2.COLOR_BGR2RGB)
        decoded = index + 1
    if decoded != frames:
        raise EndoError(f"{entry.video} has {decoded} frames, the shard {frames}")
    images.flush()
    return SfMImages(images, maps.mask, maps.K_out, f"undistorted source video, {side}x{side} px")

"""Video frames with timestamps: a reader that yields ``(index, time_s, frame_bgr)`` and an atomic mp4 writer.

Frame times come from a sidecar ``frame,time`` CSV written by the capture program (capture clock), or else from the
container: OpenCV's ``CAP_PROP_POS_MSEC`` read after each ``read()``, never ``index / fps`` (which drifts on
variable-frame-rate files). ``CAP_PROP_FRAME_COUNT`` over-reports on real files, so it is only a hint.
"""

from __future__ import annotations

import errno
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.errors import EndoError
from endocal.textfile import cv_path, read_text

if TYPE_CHECKING:
    from endocal.plus_video import PlusVideoReader

FRAME_TIMES_HEADER = "frame,time"


def frame_times_path(video_path: str | os.PathLike) -> Path:
    """The sidecar CSV that belongs to a video: ``<video stem>.frames.csv`` beside it."""
    video_path = Path(video_path)
    return video_path.with_name(f"{video_path.stem}.frames.csv")


def read_frame_times(csv_path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a sidecar ``frame,time`` CSV: frame indices (int64) and capture-clock times in seconds (float64)."""
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        raise EndoError(f"frame-times file {csv_path} does not exist; give the sidecar written by the capture program")
    lines = [ln.strip() for ln in read_text(csv_path, "frame-times file").splitlines() if ln.strip()]
    if not lines or lines[0].replace(" ", "").lower() != FRAME_TIMES_HEADER:
        raise EndoError(f"{csv_path} must start with the header line '{FRAME_TIMES_HEADER}'")
    frames, times = [], []
    for lineno, line in enumerate(lines[1:], start=2):
        parts = line.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            frames.append(int(parts[0]))
            times.append(float(parts[1]))
            if abs(frames[-1]) >= 2**62:
                raise ValueError
        except ValueError:
            raise EndoError(f"{csv_path}:{lineno}: expected 'frame,time' (integer, seconds), got {line!r}") from None
    if not frames:
        raise EndoError(f"{csv_path} lists no frames after its header; give the sidecar of a recording that has frames")
    frames_arr = np.asarray(frames, dtype=np.int64)
    times_arr = np.asarray(times, dtype=np.float64)
    if (np.any(np.diff(frames_arr) <= 0) or np.any(~np.isfinite(times_arr))):
        raise EndoError(f"{csv_path}: frame indices must increase and times must be finite numbers")
    backwards = np.flatnonzero(np.diff(times_arr) <= 0)
    if backwards.size:
        k = int(backwards[0]) + 1
        raise EndoError(f"{csv_path}:{k + 2}: frame {frames_arr[k]} is at {float(times_arr[k])!r} s, not after "
                        f"frame {frames_arr[k - 1]} ({float(times_arr[k - 1])!r} s); {backwards.size} time(s) repeat "
                        "or go back, so the frame rate is undefined: fix the capture clock or rewrite the file")
    return frames_arr, times_arr


def write_frame_times(csv_path: str | os.PathLike, frames: np.ndarray, times: np.ndarray) -> Path:
    """Write a sidecar ``frame,time`` CSV atomically (times with microsecond-and-better precision)."""
    from endocal.artifacts import atomic_path

    frames = np.asarray(frames, dtype=np.int64).ravel()
    times = np.asarray(times, dtype=np.float64).ravel()
    if frames.shape != times.shape:
        raise EndoError(f"{len(frames)} frame indices but {len(times)} times; give one time per frame")
    with atomic_path(csv_path) as tmp:
        body = "".join(f"{f},{t:.9f}\n" for f, t in zip(frames.tolist(), times.tolist(), strict=True))
        tmp.write_text(FRAME_TIMES_HEADER + "\n" + body)
    return Path(csv_path)


class VideoReader:
    """Sequential reader of a video file yielding ``(index, time_s, frame_bgr)``.

    ``frame_times`` is a sidecar CSV path (or ``(frames, times)`` arrays): its times replace the container's, and its
    row count is the length. Without it the length is found by decoding the file once, on first ``len()``.
    ``threads`` sets the decoder's threads (None: OpenCV's default); one is cheapest per frame where the caller
    already runs several videos or a processing thread in parallel. With ``reuse_buffer`` every frame is decoded
    into the same array, so each frame yielded is overwritten by the next: for a caller done with a frame before it
    asks for the next (no fresh 0.9 MB array per 640x480 frame, and the buffer stays in cache).

    The capture opened (and its first frame decoded) to check the file serves the first iteration, so a reader made
    and read through decodes the file once.
    """

    def __init__(self, path: str | os.PathLike, frame_times: str | os.PathLike | tuple | None = None,
                 threads: int | None = None, reuse_buffer: bool = False) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise EndoError(f"video {self.path} does not exist")
        self._threads = threads
        self._reuse_buffer = reuse_buffer
        cap = self._open()
        ok = cap.isOpened()
        if ok:
            ok, first = cap.read()
        if not ok:
            cap.release()
            raise EndoError(f"cannot open video {self.path} (not a video, or a codec OpenCV lacks); "
                            "re-encode it as mp4")
        self.fps = float(cap.get(cv2.CAP_PROP_FPS))
        self.size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self.frame_count_hint = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._opened: tuple[Any, float, np.ndarray] | None = (cap, cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, first)
        self._times: np.ndarray | None = None
        if frame_times is not None:
            frames, times = (read_frame_times(frame_times) if isinstance(frame_times, str | os.PathLike)
                             else (np.asarray(frame_times[0]), np.asarray(frame_times[1], dtype=np.float64)))
            if frames.size and not np.array_equal(frames, np.arange(len(frames))):
                cap.release()
                raise EndoError(f"frame-times for {self.path.name} must list frames 0, 1, 2, ... without gaps")
            self._times = times
        self._count: int | None = None if self._times is None else len(self._times)

    @property
    def frame_times(self) -> np.ndarray | None:
        """The sidecar's capture times, one per frame (None: the container's times are used)."""
        return self._times

    @property
    def reuse_buffer(self) -> bool:
        """Whether every frame is decoded into the same array (a consumer that keeps frames must copy them)."""
        return self._reuse_buffer

    def _open(self) -> Any:
        import cv2

        source = cv_path(self.path, "video")
        if self._threads is None:
            return cv2.VideoCapture(source)
        cap = cv2.VideoCapture(source, cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, int(self._threads)])
        # A backend without the threads property may refuse the parameter: open it with its defaults then.
        return cap if cap.isOpened() else cv2.VideoCapture(source)

    def __len__(self) -> int:
        if self._count is None:
            self._count = sum(1 for _ in self._decode())
        return self._count

    def _decode(self) -> Iterator[tuple[float, np.ndarray]]:
        import cv2

        opened, self._opened = self._opened, None
        cap = self._open() if opened is None else opened[0]
        frame = None
        try:
            if opened is not None:
                frame = opened[2]
                yield opened[1], frame
            while True:
                ok, frame = cap.read(frame if self._reuse_buffer else None)
                if not ok:
                    return
                yield cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, frame
        finally:
            cap.release()

    def __iter__(self) -> Iterator[tuple[int, float, np.ndarray]]:
        n = 0
        for index, (container_time_s, frame) in enumerate(self._decode()):
            if self._times is not None:
                if index >= len(self._times):
                    raise EndoError(f"{self.path.name} has more frames than its frame-times file ({len(self._times)})")
                yield index, float(self._times[index]), frame
            else:
                yield index, container_time_s, frame
            n = index + 1
        if self._times is not None and n < len(self._times):
            raise EndoError(f"{self.path.name} has {n} frames but its frame-times file lists {len(self._times)}")
        self._count = n


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float,
                frame_times: np.ndarray | None = None, force: bool = True) -> Path:
    """Write BGR uint8 frames to an mp4 (fourcc ``mp4v``) atomically; with ``frame_times`` also the sidecar CSV.

    The sidecar ``<stem>.frames.csv`` holds one capture-clock time per written frame. Returns the video path.
    """
    import cv2

    from endocal.artifacts import atomic_path

    path = Path(path)
    for existing in (path, frame_times_path(path) if frame_times is not None else None):
        if existing is not None and existing.exists() and not force:
            raise EndoError(f"{existing} exists; pass --force to overwrite it")
    # OpenCV picks the container from the file extension, so the temporary name keeps it.
    with atomic_path(path, force=force, suffix=f".part{path.suffix}") as tmp_path:
        writer = None
        count = 0
        try:
            for frame in frames:
                frame = np.ascontiguousarray(frame, dtype=np.uint8)
                if frame.ndim == 2:
                    frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                if writer is None:
                    h, w = frame.shape[:2]
                    writer = cv2.VideoWriter(cv_path(tmp_path, "video"), cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                                             (w, h))
                    if not writer.isOpened():
                        raise EndoError(f"cannot write video {path}; check the folder is writable")
                    size = (w, h)
                elif (frame.shape[1], frame.shape[0]) != size:
                    raise EndoError(f"frame {count} is {frame.shape[1]}x{frame.shape[0]}, expected {size[0]}x{size[1]}")
                writer.write(frame)
                count += 1
            if writer is None:
                raise EndoError(f"no frames to write to {path}")
        finally:
            if writer is not None:
                writer.release()
        # OpenCV's writer drops a failed write (a full disk, a file-size limit) without a word: count what the
        # container holds (exact for mp4v, whose header lists every frame).
        check = cv2.VideoCapture(cv_path(tmp_path, "video"))
        written = int(check.get(cv2.CAP_PROP_FRAME_COUNT)) if check.isOpened() else 0
        check.release()
        if written != count:
            full = shutil.disk_usage(tmp_path.parent).free < (1 << 20)
            raise OSError(errno.ENOSPC if full else errno.EIO,
                          "No space left on device" if full else f"only {written} of {count} frames were written",
                          str(path))
        if frame_times is not None:
            times = np.asarray(frame_times, dtype=np.float64).ravel()
            if len(times) != count:
                raise EndoError(f"{count} frames written but {len(times)} frame times given")
            write_frame_times(frame_times_path(path), np.arange(count), times)
    return path


def open_video(path: str | os.PathLike, frame_times: str | os.PathLike | tuple | None = None,
               threads: int | None = None, reuse_buffer: bool = False) -> VideoReader | PlusVideoReader:
    """A frame reader for ``path``: ``PlusVideoReader`` for a PLUS ``.igs.mha`` buffer (its own frame times), else
    ``VideoReader`` (with the optional frame-times sidecar, ``threads`` decoder threads and ``reuse_buffer``)."""
    from endocal.plus_video import PlusVideoReader, is_plus_video

    if not is_plus_video(path):
        return VideoReader(path, frame_times, threads, reuse_buffer)
    if frame_times is not None:
        raise EndoError(f"{path} is a PLUS sequence file with its own frame times; drop its frame_times")
    return PlusVideoReader(path)

"""``endo build-dataset``: a session's videos and tracker logs into anchored, undistorted HDF5 shards + manifest.json.

Per sequence (docs/design.md, "Dataset on disk"):

1. decode frames with their capture-clock times (the sidecar ``frame,time`` CSV when the manifest names one, the
   frames' own ``Timestamp`` in a PLUS ``.igs.mha`` tracked video buffer, else container times);
2. tracker time = capture time + ``time_offset_s`` (handeye.json, or the sequence's ``time_offset`` in session.toml);
   marker poses are interpolated at those times
   within contiguous OK segments only (``endocal.sync.interpolate_poses``: never across gaps, never extrapolated),
   relative to the reference tool when the entry names one, after the tracker's white noise is smoothed out of
   each OK segment (``endocal.sync.smooth_stream``, local-linear Gaussian kernel, sigma ``smooth_s``, 30 ms by
   default; 0 turns it off);
3. ``T_tracker_camera = T_tracker_marker @ T_marker_camera``, anchored to the first valid frame:
   ``T_anchor_camera(t) = inv(T_tracker_camera(t0)) @ T_tracker_camera(t)``; frames without a pose keep
   ``valid=False`` and a NaN pose;
4. each frame is undistorted straight to the S x S output with maps computed once per camera
   (``endocal.camera.undistort_maps``), masked to the field of view and stored RGB; texture and brightness
   (``endocal.scores``) are computed on that undistorted S x S image over the FOV mask (not on the raw frame);
5. once the shards are written (or kept), each sequence's own clock offset is re-estimated from its shard's images
   and tracker log (``endocal.clock``; ``clock_check=False`` turns it off), reported in the manifest and the build
   summary, and a warning is returned when it is more than three uncertainties (each at least 8 ms, so at least
   24 ms) from the offset the sequence was built with: the clocks drift over a session, and a restarted capture card
   shifts them.

Decoding (one decoder thread per video) and the remap to S x S run in a background thread (the full frame is
remapped while still in cache and only the small image crosses threads) so they overlap scoring and writing; each
uncompressed frame goes to its HDF5 chunk directly, and a shard's tail (closing, hashing, renaming) overlaps the
next sequence's decoding. With ``workers`` > 1 the sequences are built in a process pool, the longest first, each
worker single-threaded in OpenCV. Images are stored uncompressed by default
because compression slows the build more than it saves space (BENCHMARKS.md); ``compression="lzf"`` (or gzip) opts in.

Bad input policy: every problem of the session (missing files, unknown tools, no tracking overlap, empty split,
camera size mismatch) is collected before anything is built and reported in one EndoError. By default the whole
build is refused; with ``skip_bad`` broken sequences are left out (and listed) while the rest is built, unless a
split would end up empty. Finished shards are never touched by a refused build.

Resumable: a shard stores the SHA-256 of its inputs (video, frame times, tracker log, camera.json, handeye.json)
and of the build config; a shard whose key matches is kept. manifest.json is written last. A finished dataset is
updated in place when its inputs change (only their shards are rebuilt), but not rebuilt with other settings
(``REBUILD_SETTINGS``: size, max gap, smoothing, compression) without ``force``.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import json
import os
import queue as queue_mod
import threading
import time as time_mod
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from endocal.artifacts import Hashed, header, read_json, sha256_file, write_json
from endocal.camera import CameraModel, UndistortMaps, undistort_maps, undistorted_camera
from endocal.dataset.contract import DATASET_SCHEMA, DATASET_SCHEMA_VERSION, window_starts
from endocal.dataset.hashcache import CACHE_NAME, HashCache
from endocal.dataset.session import SPLITS, SequenceEntry, Session, format_problems, load_session
from endocal.dataset.shard import (
    SHARD_SCHEMA_VERSION,
    ShardWriter,
    read_shard_arrays,
    read_shard_attrs,
    recorded_sha256,
)
from endocal.dataset.stats import dataset_stats
from endocal.errors import EndoError
from endocal.geometry import anchor
from endocal.handeye import HandEyeResult
from endocal.pools import opencv_single_threaded, stop_pool, usable_cores, worker_context
from endocal.scores import FovScores
from endocal.tracking.stream import PoseStream
from endocal.validation import check_build_options
from endocal.writable import check_room

if TYPE_CHECKING:
    from endocal.clock import ClockEstimate, ClockUnmeasured

COMPRESSIONS = (None, "lzf", "gzip")
# A sequence's own offset further than 3 uncertainties, each at least this, from the one it is built with is
# reported: the check's standard error comes from 8 blocks and is itself uncertain by ~30 %, and sharp images can
# report a few ms where the tracker's noise leaves ~10 ms (docs/tuning.md).
CLOCK_SCATTER_S = 0.008
SCORES_NOTE = "texture and brightness: endocal.scores over the FOV mask of the undistorted SxS image"

# (sequence id, frames done, frames total); total is a hint when the video has no frame-times file.
ProgressFn = Callable[[str, int, int], None]


# The settings of a finished dataset that a rerun may not change without --force: every shard would be rebuilt, and
# the dataset the user has would be gone. (Another horizon keeps the shards and only recomputes the stats.)
REBUILD_SETTINGS = ("size", "max_gap_s", "smooth_s", "compression")
MANIFEST_ASIDE = ".manifest.json.replaced"  # the finished dataset's manifest while a rebuild replaces shards


@dataclass(frozen=True)
class BuildConfig:
    """Options of one build. ``size``, ``max_gap_s`` and ``compression`` shape the shards; ``horizon`` the stats."""

    size: int = 160
    horizon: int = 8
    max_gap_s: float = 0.05
    smooth_s: float = 0.03  # sigma of the tracker-noise smoothing (endocal.sync.smooth_stream); 0 = off
    workers: int = 1
    force: bool = False
    skip_bad: bool = False
    compression: str | None = None
    clock_check: bool = True  # re-estimate each sequence's clock offset from its video (endocal.clock)

    def shard_key_config(self) -> dict[str, Any]:
        """The part of the config a shard's content depends on (its change forces a rebuild)."""
        return {"size": self.size, "max_gap_s": self.max_gap_s, "smooth_s": self.smooth_s,
                "compression": self.compression, "shard_schema_version": SHARD_SCHEMA_VERSION}


@dataclass
class SequenceSummary:
    """What happened to one sequence: built or kept (unchanged inputs), and its counts."""

    sequence: str
    specimen: str
    split: str
    status: str  # "built" | "kept"
    frames: int
    valid: int
    windows: int
    seconds: float = 0.0
    time_offset_s: float = 0.0  # the offset it was built with
    # Its own offset, from its video; why there is none (ClockUnmeasured); None: not checked.
    clock: ClockEstimate | ClockUnmeasured | None = None


@dataclass
class BuildResult:
    """The manifest written, one summary per sequence, the broken entries left out (with ``skip_bad``), warnings
    (clock offsets that disagree), and the build's wall and CPU seconds (this process and its workers)."""

    manifest: Path
    sequences: list[SequenceSummary]
    skipped: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    cpu_s: float = 0.0


# ---- per-sequence computation (arrays in, arrays out) -----------------------------------------------------------


def camera_poses(T_tracker_marker: np.ndarray, valid: np.ndarray, T_marker_camera: np.ndarray) -> np.ndarray:
    """Anchored camera poses ``T_anchor_camera`` (N, 4, 4) from interpolated marker poses; NaN where not valid.

    ``T_tracker_camera = T_tracker_marker @ T_marker_camera`` (eye-in-hand), anchored to the first valid frame.
    """
    valid = np.asarray(valid, dtype=bool)
    out = np.full((len(valid), 4, 4), np.nan)
    if valid.any():
        T_tracker_camera = np.asarray(T_tracker_marker, dtype=np.float64)[valid] @ T_marker_camera
        out[valid] = anchor(T_tracker_camera, 0)
    return out


@dataclass(frozen=True)
class FrameProcessor:
    """Undistort, mask and score one frame with remap tables computed once per camera.

    The tables are ``endocal.camera.undistort_maps``'s, with the pixels outside the FOV mask pointed outside the
    source image (so the remap itself writes 0 there: no per-frame masking pass) and converted once to OpenCV's
    fixed-point form (1/32 px), which remaps about twice as fast as float tables. Pool workers call ``undistort``
    in the decode thread (right after decoding, while the full frame is still in that core's cache: only the S x S
    result crosses threads) and ``score`` on the result in the writing thread; a build in one process calls
    ``__call__``, both, in the writing thread (``_write_sequence``).
    """

    map1: np.ndarray
    map2: np.ndarray
    mask: np.ndarray
    scores: FovScores

    @classmethod
    def from_maps(cls, maps: UndistortMaps) -> FrameProcessor:
        import cv2

        map_x = np.where(maps.mask, maps.map_x, -16.0).astype(np.float32)
        map_y = np.where(maps.mask, maps.map_y, -16.0).astype(np.float32)
        map1, map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        return cls(map1, map2, maps.mask.copy(), FovScores(maps.mask, zero_outside=True))

    def undistort(self, frame_bgr: np.ndarray) -> np.ndarray:
        """The undistorted S x S BGR image, 0 outside the FOV mask."""
        import cv2

        return cv2.remap(frame_bgr, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def score(self, undistorted_bgr: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The RGB image to store and its texture and brightness (``endocal.scores`` over the mask)."""
        import cv2

        texture, brightness = self.scores(undistorted_bgr)
        return cv2.cvtColor(undistorted_bgr, cv2.COLOR_BGR2RGB), texture, brightness

    def __call__(self, frame_bgr: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The undistorted, masked RGB image and its texture and brightness (``endocal.scores`` over the mask)."""
        return self.score(self.undistort(frame_bgr))


def _prefetched(frames: Iterator[Any], depth: int = 8, batch: int = 8) -> Iterator[Any]:
    """Iterate ``frames`` from a background thread (OpenCV decodes, and remaps where the generator does, without the
    GIL), so producing one frame overlaps processing and writing the previous ones. Items cross the queue in lists
    of ``batch`` (one lock hand-off per list, not per frame)."""
    items: queue_mod.Queue = queue_mod.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                items.put(item, timeout=0.1)
                return True
            except queue_mod.Full:
                continue
        return False

    def produce() -> None:
        try:
            chunk: list[Any] = []
            for item in frames:
                chunk.append(item)
                if len(chunk) == batch:
                    if not put(chunk):
                        return
                    chunk = []
            if (not chunk or put(chunk)) and put(end):
                return
        except BaseException as err:  # handed to the consumer, which re-raises it
            put(err)

    thread = threading.Thread(target=produce, daemon=True)
    thread.start()
    try:
        while True:
            item = items.get()
            if item is end:
                return
            if isinstance(item, BaseException):
                raise item
            yield from item
    finally:
        stop.set()
        thread.join()


def _tracker_stream(entry: SequenceEntry) -> PoseStream:
    from endocal.tracking import read_tracker

    streams = read_tracker(entry.tracker, tool=entry.tool, reference_tool=entry.reference_tool,
                           **entry.tracker_options())
    return next(iter(streams.values()))


def time_offset_of(entry: SequenceEntry, handeye: HandEyeResult) -> float:
    """The clock offset a sequence is built with: its session.toml ``time_offset``, else handeye.json's."""
    return handeye.time_offset_s if entry.time_offset is None else entry.time_offset


def _interpolate(stream: PoseStream, tracker_times: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    from endocal.sync import interpolate_poses

    T_tracker_marker, valid = interpolate_poses(stream, tracker_times, max_gap_s=max_gap_s)
    return np.asarray(T_tracker_marker, dtype=np.float64), np.asarray(valid, dtype=bool)


@dataclass(frozen=True)
class _Checked:
    """What the checks of one sequence read, kept for its build."""

    stream: PoseStream  # the tool's poses (relative to the reference tool if any), smoothed
    # The interpolation at the sidecar's capture times (tracker times, T_tracker_marker, valid), reused when the
    # decoded frames carry exactly those times; None without a sidecar.
    poses: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    frame_times: tuple[np.ndarray, np.ndarray] | None  # the sidecar's (frames, times), read once
    frames: int  # the sidecar's row count, else the container's (over-reporting) frame count


@dataclass(frozen=True)
class _Job:
    entry: SequenceEntry
    split: str
    shard: Path
    processor: FrameProcessor
    checked: _Checked
    handeye: HandEyeResult
    config: BuildConfig
    attrs: dict[str, Any]


def _write_sequence(job: _Job, report: Callable[[int, int], None],
                    remap_while_writing: bool = False) -> Callable[[], SequenceSummary]:
    """Decode, undistort, score and write one sequence's frames into its shard (still under a temporary name);
    returns the step that finishes the shard: poses and per-frame arrays, then close, hash and rename (atomically).

    The decoding thread remaps each frame itself (only the S x S result crosses threads) unless
    ``remap_while_writing``: then the writing thread remaps too, which balances the two threads when the build has a
    second core to itself (one worker: 19 % faster; with two workers, four busy threads on two cores, it was 18 %
    slower; BENCHMARKS.md).
    """
    from endocal.video import open_video

    start = time_mod.perf_counter()
    entry = job.entry
    if remap_while_writing:
        reader = open_video(entry.video, job.checked.frame_times, threads=1)
        frames = _prefetched(iter(reader), depth=4, batch=2)
        process = job.processor
    else:
        # Each frame is remapped before the next is decoded, so one buffer serves them all.
        reader = open_video(entry.video, job.checked.frame_times, threads=1, reuse_buffer=True)
        undistort = job.processor.undistort
        frames = _prefetched((index, time_s, undistort(frame)) for index, time_s, frame in reader)
        process = job.processor.score
    total = len(reader) if entry.frame_times is not None else max(reader.frame_count_hint, 1)
    times, textures, brightness = [], [], []
    report(0, total)
    with contextlib.ExitStack() as stack:
        writer = stack.enter_context(ShardWriter(job.shard, job.config.size, compression=job.config.compression))
        for index, time_s, image in frames:
            rgb, texture, bright = process(image)
            writer.append(rgb)
            times.append(time_s)
            textures.append(texture)
            brightness.append(bright)
            if index % 16 == 15:
                report(index + 1, total)
        open_shard = stack.pop_all()

    def finish() -> SequenceSummary:
        with open_shard:
            valid = _finish_shard(job, writer, np.asarray(times, dtype=np.float64), np.asarray(textures),
                                  np.asarray(brightness), reader.fps)
        report(len(times), len(times))
        return SequenceSummary(entry.id, entry.specimen, job.split, "built", len(times), int(valid.sum()),
                               int(len(window_starts(valid, job.config.horizon))), time_mod.perf_counter() - start)

    return finish


def _finish_shard(job: _Job, writer: ShardWriter, time_arr: np.ndarray, texture: np.ndarray, brightness: np.ndarray,
                  container_fps: float) -> np.ndarray:
    """Pose the written frames (step 2-3 of the module docstring) and write the per-frame arrays and attributes;
    returns which frames have a pose."""
    tracker_times = time_arr + time_offset_of(job.entry, job.handeye)
    poses = job.checked.poses
    if poses is not None and np.array_equal(poses[0], tracker_times):
        T_tracker_marker, valid = poses[1], poses[2]
    else:
        T_tracker_marker, valid = _interpolate(job.checked.stream, tracker_times, job.config.max_gap_s)
    pose = camera_poses(T_tracker_marker, valid, job.handeye.T_marker_camera)
    anchor_index = int(np.argmax(valid)) if valid.any() else -1
    # The anchor's tracker pose, so the anchored poses can be taken back into the tracker frame.
    T_tracker_anchor = (T_tracker_marker[anchor_index] @ job.handeye.T_marker_camera if anchor_index >= 0
                        else np.full((4, 4), np.nan))
    fps = float(1.0 / np.median(np.diff(time_arr))) if len(time_arr) > 1 else container_fps
    attrs = dict(job.attrs, fps=fps, anchor_index=anchor_index, valid_frames=int(valid.sum()),
                 T_tracker_anchor=T_tracker_anchor)
    writer.finish(job.processor.mask, time_arr, pose, valid, texture, brightness, attrs)
    return valid


@contextlib.contextmanager
def _children_ignore_interrupt() -> Iterator[None]:
    """Ignore SIGINT while the block starts processes (they inherit it through exec), then restore the handler.

    The terminal sends Ctrl-C to every process of the command; only this one must act on it (a child interrupted
    while importing prints its own traceback). A Ctrl-C during the block itself is lost.
    """
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


_PROGRESS_QUEUE: Any = None  # in a pool worker: where it reports (sequence id, frames done, frames total)


def _init_worker(progress_queue: Any) -> None:
    """Process-pool initialiser: keep the progress queue (a multiprocessing queue can only be handed over as a process
    starts); Ctrl-C is the parent's to handle (it stops the workers), not each worker's; OpenCV runs single-threaded
    (the workers are the parallelism: two must not oversubscribe the cores)."""
    import signal

    import cv2

    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)


def _worker(job: _Job) -> tuple[SequenceSummary, float]:
    """Process-pool entry point: each worker opens its own files and reports progress through the queue it was
    started with; returns the summary and the CPU seconds the worker spent on it."""
    cpu = time_mod.process_time()
    summary = _write_sequence(job, lambda done, total: _PROGRESS_QUEUE.put((job.entry.id, done, total)))()
    return summary, time_mod.process_time() - cpu


# ---- checks: every problem of the session in one pass -----------------------------------------------------------


def check_sequence(entry: SequenceEntry, camera: CameraModel | None, handeye: HandEyeResult | None,
                   max_gap_s: float, smooth_s: float = 0.0) -> tuple[list[str], PoseStream | None]:
    """Problems of one sequence that need its files: video opens at the camera's size, tracker log readable with the
    tool (and reference tool), and at least one frame with a tracked pose (tracking overlaps the video).

    Returns the problems and the tool's pose stream, smoothed with ``smooth_s`` (None when the log could not be
    used)."""
    problems, checked = _check_sequence(entry, camera, handeye, max_gap_s, smooth_s)
    return problems, None if checked is None else checked.stream


def _check_sequence(entry: SequenceEntry, camera: CameraModel | None, handeye: HandEyeResult | None, max_gap_s: float,
                    smooth_s: float) -> tuple[list[str], _Checked | None]:
    """``check_sequence``, with what it read for the build to reuse (None when the log could not be used)."""
    from endocal.plus_video import PlusVideoReader
    from endocal.video import VideoReader, open_video

    poses = None
    problems: list[str] = []
    reader = frame_times = None
    try:
        reader = open_video(entry.video, entry.frame_times, threads=1)
    except EndoError as err:
        problems.append(str(err))
    if isinstance(reader, VideoReader) and reader.frame_times is not None:
        frame_times = (np.arange(len(reader.frame_times)), reader.frame_times)
    if reader is not None and camera is not None and reader.size != camera.image_size:
        problems.append(f"video is {reader.size[0]}x{reader.size[1]} but camera.json is for "
                        f"{camera.width}x{camera.height}; calibrate this endoscope/resolution")
    stream = None
    try:
        from endocal.sync import smooth_stream

        stream = smooth_stream(_tracker_stream(entry), smooth_s, max_gap_s)
    except EndoError as err:
        problems.append(str(err))
    if reader is not None and stream is not None and handeye is not None:
        if frame_times is not None:
            capture_times = frame_times[1]
        elif isinstance(reader, PlusVideoReader):
            capture_times = reader.times
        else:
            # Container times start at 0; without decoding, the frame-count hint and fps bound them.
            n = max(reader.frame_count_hint, 1)
            capture_times = np.arange(n) / (reader.fps if reader.fps > 0 else 30.0)
        tracker_times = capture_times + time_offset_of(entry, handeye)
        T_tracker_marker, valid = _interpolate(stream, tracker_times, max_gap_s)
        if entry.frame_times is not None or isinstance(reader, PlusVideoReader):
            poses = (tracker_times, T_tracker_marker, valid)
        if not valid.any():
            span = (f"{stream.times[0]:.3f}..{stream.times[-1]:.3f} s" if len(stream) else "empty")
            problems.append(f"no tracking overlap: frames at tracker time {tracker_times[0]:.3f}.."
                            f"{tracker_times[-1]:.3f} s, log covers {span}; check the frame times and time offset")
    if stream is None:
        return problems, None
    frames = len(frame_times[0]) if frame_times is not None else max(reader.frame_count_hint if reader else 0, 1)
    return problems, _Checked(stream, poses, frame_times, frames)


def _shard_path(out_dir: Path, entry: SequenceEntry) -> Path:
    return out_dir / "shards" / entry.specimen / f"{entry.id}.h5"


def _input_hashes(entry: SequenceEntry, camera: Hashed, handeye: Hashed, cache: HashCache) -> dict[str, str]:
    hashes = {"video": cache.sha256(entry.video), "tracker": cache.sha256(entry.tracker),
              "camera": camera.sha256, "handeye": handeye.sha256}
    if entry.frame_times is not None:
        hashes["frame_times"] = cache.sha256(entry.frame_times)
    return hashes


def _build_key(hashes: dict[str, str], entry: SequenceEntry, split: str, config: BuildConfig) -> str:
    described = {k: v for k, v in entry.to_dict().items() if k not in ("video", "tracker", "frame_times")}
    # The split is a shard attribute, so a specimen moved to another split rebuilds its shards.
    text = json.dumps({"inputs": hashes, "entry": described, "split": split, "config": config.shard_key_config()},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _shard_is_current(path: Path, key: str, cache: HashCache) -> bool:
    """The shard was built from these inputs and its bytes are those its writer recorded (a shard changed after
    the build, e.g. corrupted on disk, is rebuilt rather than kept with its new hash)."""
    if not path.is_file():
        return False
    try:
        if read_shard_attrs(path).get("build_key") != key:
            return False
    except EndoError:
        return False
    return recorded_sha256(path) == cache.sha256(path)


def _prepare_out_dir(out_dir: Path, config: BuildConfig) -> None:
    """Refuse to write into a folder that holds something other than an endo dataset, or a finished dataset built
    with other settings (unless ``config.force``). A finished dataset of the same settings is updated in place:
    the shards whose inputs changed are rebuilt, the others kept."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise EndoError(f"{out_dir} exists and is not a folder; choose another output folder")
    manifest = out_dir / "manifest.json"
    if manifest.is_file() and config.force:
        return  # whatever the manifest says (another size, a newer endo, no schema_version): --force rebuilds
    if manifest.is_file():
        doc = read_json(manifest, DATASET_SCHEMA)
        if doc["schema_version"] > DATASET_SCHEMA_VERSION:
            raise EndoError(f"{out_dir} holds a dataset of schema version {doc['schema_version']} (a newer endo; "
                            f"this one writes {DATASET_SCHEMA_VERSION}); pass --force to rebuild it with this endo, "
                            "or choose another --out")
        built = doc.get("config", {})
        wanted = asdict(config)
        changed = [f"{name} {built[name]} (this build: {wanted[name]})" for name in REBUILD_SETTINGS
                   if name in built and built[name] != wanted[name]]
        if changed:
            raise EndoError(f"{out_dir} holds a dataset built with {', '.join(changed)}; pass --force to rebuild it "
                            "with this build's settings, or choose another --out")
        return
    # A build that failed after replacing shards leaves shards/ and the hash cache: still this dataset's folder, so
    # the rerun may resume it (and one killed before it could put its manifest back, that manifest).
    others = [p.name for p in out_dir.iterdir() if p.name not in ("shards", CACHE_NAME, MANIFEST_ASIDE)]
    if others and not config.force:
        raise EndoError(f"{out_dir} is not empty and holds no endo dataset ({', '.join(sorted(others)[:3])}...); "
                        "choose an empty folder or pass --force")


def _restore_manifest(out_dir: Path) -> None:
    """Put back the manifest a build set aside (``MANIFEST_ASIDE``) when every shard it lists is still the one it
    lists (by the SHA-256 each shard's writer recorded): the dataset is as it was before the build started.
    Otherwise the set-aside manifest describes shards that are gone, and is removed."""
    aside = out_dir / MANIFEST_ASIDE
    if not aside.is_file() or (out_dir / "manifest.json").exists():
        aside.unlink(missing_ok=True)
        return
    try:
        shards = json.loads(aside.read_text())["shards"]
        unchanged = all(recorded_sha256(out_dir / item["path"]) == item["sha256"] for item in shards)
    except (OSError, ValueError, KeyError, TypeError):
        unchanged = False
    if unchanged:
        os.replace(aside, out_dir / "manifest.json")
    else:
        aside.unlink()


def _remove_stale_temporaries(out_dir: Path) -> None:
    """Delete shard temporaries (``.<name>.h5.*.part``) a killed or interrupted build left behind."""
    shards = out_dir / "shards"
    if shards.is_dir():
        for tmp in shards.glob("*/.*.h5.*.part"):
            tmp.unlink()


def _run_jobs(jobs: list[_Job], frames: list[int], workers: int, progress: ProgressFn | None
              ) -> tuple[list[SequenceSummary], list[tuple[str, str]], float]:
    """Build every job (in this process for one worker, else in a process pool, the most ``frames`` first); collect
    failures, never stop. Returns the summaries, the failures and the CPU seconds spent in worker processes."""
    if workers <= 1 or len(jobs) <= 1:
        return (*_run_in_process(jobs, progress), 0.0)
    longest_first = [jobs[i] for i in sorted(range(len(jobs)), key=lambda i: -frames[i])]
    return _run_in_pool(longest_first, workers, progress)


def _run_in_process(jobs: list[_Job], progress: ProgressFn | None
                    ) -> tuple[list[SequenceSummary], list[tuple[str, str]]]:
    """Build the jobs one after another in this process. Each shard is finished (posed, closed, hashed, renamed) in
    a background thread while the next sequence decodes: that tail is disk and hashing work without the GIL, which
    would otherwise leave the decoding idle for a tenth of each sequence's time."""
    done: list[SequenceSummary] = []
    failed: list[tuple[str, str]] = []
    lock = threading.Lock()  # reports come from this thread and the finishing one

    def reporter(sequence: str) -> Callable[[int, int], None]:
        def report(d: int, t: int) -> None:
            if progress:
                with lock:
                    progress(sequence, d, t)
        return report

    def collect(finishing: list[tuple[_Job, cf.Future]], wait: bool) -> list[tuple[_Job, cf.Future]]:
        """Take the results of the finished shards (all of them with ``wait``); returns those still finishing."""
        still = []
        for job, future in finishing:
            if not (wait or future.done()):
                still.append((job, future))
                continue
            try:
                done.append(future.result())
            except EndoError as err:
                failed.append((job.entry.id, str(err)))
        return still

    finishing: list[tuple[_Job, cf.Future]] = []
    with opencv_single_threaded(), cf.ThreadPoolExecutor(max_workers=1) as finisher:
        for job in jobs:
            finishing = collect(finishing, wait=False)
            try:
                finishing.append((job, finisher.submit(_write_sequence(job, reporter(job.entry.id),
                                                                       remap_while_writing=True))))
            except EndoError as err:
                failed.append((job.entry.id, str(err)))
        collect(finishing, wait=True)
    return done, failed


def _run_in_pool(jobs: list[_Job], workers: int, progress: ProgressFn | None
                 ) -> tuple[list[SequenceSummary], list[tuple[str, str]], float]:
    """Build the jobs in a pool of ``workers`` processes, one sequence per task, in the order given."""
    done: list[SequenceSummary] = []
    failed: list[tuple[str, str]] = []
    cpu_s = 0.0
    ctx = worker_context(["endocal.dataset.build", "endocal.video", "cv2", "h5py"])
    with contextlib.ExitStack() as stack:
        with _children_ignore_interrupt():
            # A plain queue rather than a manager's: no server process to start, and a put is not a round trip.
            progress_queue = ctx.Queue()
            pool = stack.enter_context(cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                                              initializer=_init_worker, initargs=(progress_queue,)))
            futures = {pool.submit(_worker, job): job for job in jobs}

        def drain() -> None:
            while True:
                try:
                    sid, d, t = progress_queue.get_nowait()
                except queue_mod.Empty:
                    return
                if progress:
                    progress(sid, d, t)

        pending = set(futures)
        try:
            while pending:
                finished, pending = cf.wait(pending, timeout=0.1)
                drain()
                for future in finished:
                    try:
                        summary, seconds = future.result()
                    except EndoError as err:
                        failed.append((futures[future].entry.id, str(err)))
                        continue
                    done.append(summary)
                    cpu_s += seconds
        except BaseException:
            # Interrupted: start no further sequence (finished shards stay; the running ones leave only temporaries,
            # which build_dataset removes once the workers are gone). The workers ignore Ctrl-C: stop them here.
            stop_pool(pool)
            raise
        drain()
    return done, failed, cpu_s


def _check_room_and_announce(jobs: list[_Job], out_dir: Path, config: BuildConfig, progress: ProgressFn | None
                             ) -> list[int]:
    """Refuse a build whose shards would not fit on the disk (``check_room``); report and return each job's frame
    count."""
    counts = [job.checked.frames for job in jobs]
    # Uncompressed images are the bulk of a shard (compression at least halves them on these masked frames).
    check_room(out_dir, int(sum(counts) * 3 * config.size**2 * (1.0 if config.compression is None else 0.5)),
               f"{len(jobs)} shard(s)")
    if progress:
        for job, count in zip(jobs, counts, strict=True):
            progress(job.entry.id, 0, count)
    return counts


def build_dataset(session_path: str | os.PathLike, camera_path: str | os.PathLike, handeye_path: str | os.PathLike,
                  out_dir: str | os.PathLike, config: BuildConfig | None = None,
                  progress: ProgressFn | None = None) -> BuildResult:
    """Build (or finish, or update) the dataset in ``out_dir`` from a session; returns what was done.

    See the module docstring for the per-frame computation, the bad-input policy and resumability.
    """
    config = config or BuildConfig()
    check_build_options(config.size, config.horizon, config.max_gap_s, config.smooth_s, config.workers)
    if config.compression not in COMPRESSIONS:
        raise EndoError(f"unknown compression {config.compression!r}; use none, lzf or gzip")
    start, cpu_start = time_mod.perf_counter(), time_mod.process_time()
    camera_path, handeye_path, out_dir = Path(camera_path), Path(handeye_path), Path(out_dir)
    session = load_session(session_path, strict=False)
    global_problems: list[tuple[str, str]] = [p for p in session.problems if not p[0]]
    entry_problems: list[tuple[str, str]] = [p for p in session.problems if p[0]]
    camera = handeye = None
    try:
        camera = CameraModel.load(camera_path)
    except EndoError as err:
        global_problems.append(("", f"camera: {err}"))
    try:
        handeye = HandEyeResult.load(handeye_path)
    except EndoError as err:
        global_problems.append(("", f"hand-eye: {err}"))
    good: list[SequenceEntry] = []
    checked: dict[str, _Checked] = {}
    for entry in session.sequences:
        problems, result = _check_sequence(entry, camera, handeye, config.max_gap_s, config.smooth_s)
        entry_problems += [(entry.id, p) for p in problems]
        if not problems and result is not None:
            good.append(entry)
            checked[entry.id] = result
    if global_problems or (entry_problems and not config.skip_bad):
        raise EndoError(format_problems(session.path, global_problems + entry_problems))
    usable = Session(session.path, session.name, session.split, good, session.calibration)
    empty = [name for name in SPLITS if not usable.sequences_in(name)]
    if empty:
        raise EndoError(format_problems(session.path, entry_problems + [
            ("", f"split {name!r} has no usable sequence left") for name in empty]))
    assert camera is not None and handeye is not None
    # Hashed once: the shards' attributes and the manifest's header name the same bytes, also when a file is
    # replaced while the build runs.
    camera_file, handeye_file = Hashed(camera_path, sha256_file(camera_path)), Hashed(handeye_path,
                                                                                     sha256_file(handeye_path))

    if out_dir.is_dir():
        _restore_manifest(out_dir)  # set aside by a build that was killed before it could put it back
    _prepare_out_dir(out_dir, config)
    _remove_stale_temporaries(out_dir)
    previous_clocks = _previous_clocks(out_dir)
    processor = FrameProcessor.from_maps(maps := undistort_maps(camera, config.size))
    # A rerun re-reads only the inputs and shards that changed (size, times, inode) since it last hashed them.
    cache = HashCache(out_dir)
    jobs, kept = [], []
    for entry in good:
        shard = _shard_path(out_dir, entry)
        hashes = _input_hashes(entry, camera_file, handeye_file, cache)
        split = usable.split_of(entry.specimen) or ""
        key = _build_key(hashes, entry, split, config)
        if not config.force and _shard_is_current(shard, key, cache):
            kept.append((entry, split, shard))
            continue
        attrs = {"sequence": entry.id, "specimen": entry.specimen, "split": split, "side": entry.side,
                 "phase": entry.phase, "tool": entry.tool, "reference_tool": entry.reference_tool or "",
                 "size": config.size, "time_offset_s": time_offset_of(entry, handeye), "max_gap_s": config.max_gap_s,
                 "smooth_s": config.smooth_s,
                 "inputs_sha256": json.dumps(hashes, sort_keys=True), "build_key": key, "scores": SCORES_NOTE}
        jobs.append(_Job(entry, split, shard, processor, checked[entry.id], handeye, config, attrs))
    frames = _check_room_and_announce(jobs, out_dir, config, progress)
    if jobs and (out_dir / "manifest.json").is_file():
        # The old manifest would describe shards about to change: set aside, and put back if the build stops
        # before it has replaced any of them; the new one is written when all are done.
        os.replace(out_dir / "manifest.json", out_dir / MANIFEST_ASIDE)
    try:
        summaries, failed, worker_cpu_s = _run_jobs(jobs, frames, config.workers, progress)
        if failed:
            raise EndoError(format_problems(session.path, failed, what="build of session"))
    except BaseException:
        _remove_stale_temporaries(out_dir)  # the shards being written when Ctrl-C or SIGTERM came
        _restore_manifest(out_dir)
        raise
    for entry, split, shard in kept:
        valid = read_shard_arrays(shard, ("valid",))["valid"]
        summaries.append(SequenceSummary(entry.id, entry.specimen, split, "kept", len(valid), int(valid.sum()),
                                         int(len(window_starts(valid, config.horizon)))))
        if progress:
            progress(entry.id, len(valid), len(valid))
    summaries.sort(key=lambda s: [e.id for e in good].index(s.sequence))
    warnings = _check_clocks(summaries, {e.id: e for e in good}, checked, out_dir, maps.K_out, handeye, config,
                             previous_clocks)
    cache.save()
    manifest = write_manifest(out_dir, usable, camera_file, handeye_file, camera, handeye, config, session_path,
                              summaries, entry_problems)
    (out_dir / MANIFEST_ASIDE).unlink(missing_ok=True)
    return BuildResult(manifest, summaries, list(entry_problems), time_mod.perf_counter() - start, warnings,
                       time_mod.process_time() - cpu_start + worker_cpu_s)


def clock_disagrees(clock: Any, time_offset_s: float) -> bool:
    """Whether a sequence's own clock estimate contradicts the offset it is built with: more than three
    uncertainties apart, each at least ``CLOCK_SCATTER_S`` (an unknown uncertainty, NaN, counts as that floor)."""
    std = clock.std_s if np.isfinite(clock.std_s) else 0.0
    return abs(clock.offset_s - time_offset_s) > 3.0 * max(std, CLOCK_SCATTER_S)


def _previous_clocks(out_dir: Path) -> dict[str, dict[str, Any]]:
    """The manifest entries (by sequence) of the finished dataset in ``out_dir`` whose clock check this version of
    it made (``endocal.clock.CHECK_VERSION``), for a rerun to reuse on the shards it keeps; empty without one."""
    from endocal.clock import CHECK_VERSION

    try:
        doc = json.loads((out_dir / "manifest.json").read_text())
        return {item["sequence"]: item for item in doc["shards"]
                if isinstance(item.get("clock_check"), dict) and item["clock_check"].get("version") == CHECK_VERSION}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _reused_clock(item: dict[str, Any] | None, summary: SequenceSummary, shard: Path,
                  time_offset_s: float) -> ClockEstimate | ClockUnmeasured | None:
    """A kept shard's clock check from the earlier manifest ``item``, when it was made on these bytes (the SHA-256
    its writer recorded) with this offset: the shard's key already holds everything else the check reads (video,
    tracker log, camera, hand-eye, max gap, smoothing)."""
    from endocal.clock import ClockEstimate, ClockUnmeasured

    if item is None or summary.status != "kept" or item.get("time_offset_s") != time_offset_s:
        return None
    if item.get("sha256") != recorded_sha256(shard):
        return None
    check = item["clock_check"]
    if "reason" in check:
        return ClockUnmeasured(str(check["reason"]))
    values = [float("nan") if check.get(k) is None else check[k] for k in ("offset_s", "std_s", "residual_px")]
    return ClockEstimate(values[0], values[1], int(check["pairs"]), values[2])


def _check_clocks(summaries: list[SequenceSummary], entries: dict[str, SequenceEntry],
                  checked: dict[str, _Checked], out_dir: Path, K: np.ndarray, handeye: HandEyeResult,
                  config: BuildConfig, previous: dict[str, dict[str, Any]] | None = None) -> list[str]:
    """Fill each summary's offset and, with ``config.clock_check``, its own offset from its video
    (``endocal.clock.check_sequence_clock``); returns a warning per sequence whose own offset contradicts the one
    it was built with (``clock_disagrees``). A sequence without an estimate keeps the reason (``ClockUnmeasured``)
    for the manifest and the table, without a warning: a search that ends at its edge means clocks more than 1.5 s
    off or a video that cannot tell, and on the demo's correct clocks it is the latter (docs/tuning.md). A kept
    shard reuses its check from the ``previous`` manifest (``_reused_clock``): a rerun that adds one sequence
    checks that one."""
    from endocal.clock import ClockEstimate, check_sequence_clock

    def own_clock(summary: SequenceSummary) -> ClockEstimate | ClockUnmeasured:
        entry = entries[summary.sequence]
        reused = _reused_clock((previous or {}).get(summary.sequence), summary, _shard_path(out_dir, entry),
                               time_offset_of(entry, handeye))
        if reused is not None:
            return reused
        return check_sequence_clock(_shard_path(out_dir, entry), checked[entry.id].stream, handeye.T_marker_camera, K,
                                    time_offset_of(entry, handeye), config.max_gap_s)

    clocks: list[ClockEstimate | ClockUnmeasured | None] = [None] * len(summaries)
    if config.clock_check:
        # One sequence a thread: the tracking (OpenCV, single-threaded here) and the offset search (numpy) run
        # without the GIL, so the sequences share the cores.
        with opencv_single_threaded(), cf.ThreadPoolExecutor(max_workers=usable_cores()) as pool:
            clocks = list(pool.map(own_clock, summaries))
    warnings = []
    for summary, clock in zip(summaries, clocks, strict=True):
        entry = entries[summary.sequence]
        summary.time_offset_s = time_offset_of(entry, handeye)
        summary.clock = clock
        if isinstance(clock, ClockEstimate) and clock_disagrees(clock, summary.time_offset_s):
            source = "handeye.json's" if entry.time_offset is None else "its session.toml time_offset"
            warnings.append(
                f"{entry.id}: its own video puts the clock offset at {1e3 * summary.clock.offset_s:.1f} ± "
                f"{1e3 * summary.clock.std_s:.1f} ms, {1e3 * (summary.clock.offset_s - summary.time_offset_s):+.1f} "
                f"ms from {source} {1e3 * summary.time_offset_s:.1f} ms; if its clocks changed (capture restarted), "
                f"set time_offset = {summary.clock.offset_s:.4f} for it in session.toml")
    return warnings


def _first_problems(problems: list[tuple[str, str]]) -> list[tuple[str, str]]:
    first: dict[str, str] = {}
    for seq_id, problem in problems:
        first.setdefault(seq_id, problem)
    return list(first.items())


def write_manifest(out_dir: Path, session: Session, camera_file: Hashed, handeye_file: Hashed, camera: CameraModel,
                   handeye: HandEyeResult, config: BuildConfig, session_path: str | os.PathLike,
                   summaries: list[SequenceSummary] | None = None,
                   skipped: list[tuple[str, str]] | None = None) -> Path:
    """Write manifest.json (atomically, last): header, splits, horizon, train-only stats, shards (with each one's
    clock offset and clock check from ``summaries``), camera, hand-eye, and the sequences ``--skip-bad`` left out
    (``skipped``: the first of each one's problems).

    Stats are computed from the shards as written (read back), exactly as ``validate_dataset`` recomputes them.
    """
    from endocal.clock import CHECK_VERSION

    shards, train = [], []
    for entry in session.sequences:
        path = _shard_path(out_dir, entry)
        arrays = read_shard_arrays(path)
        valid = arrays["valid"]
        split = session.split_of(entry.specimen)
        if split == "train":
            train.append((arrays["pose"], arrays["pose6d"], valid))
        shards.append({"path": path.relative_to(out_dir).as_posix(), "sequence": entry.id,
                       "specimen": entry.specimen, "split": split, "side": entry.side, "phase": entry.phase,
                       "frames": len(valid), "valid_frames": int(valid.sum()),
                       "windows": int(len(window_starts(valid, config.horizon))),
                       "sha256": recorded_sha256(path) or sha256_file(path)})
        summary = next((s for s in summaries or [] if s.sequence == entry.id), None)
        if summary is not None:
            shards[-1]["time_offset_s"] = summary.time_offset_s
            # null: not checked; {"reason"}: no estimate and why; else the estimate (NaN written as null).
            shards[-1]["clock_check"] = None if summary.clock is None else {
                k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in asdict(summary.clock).items()
            } | {"version": CHECK_VERSION}
    stats = dataset_stats(train, config.horizon)
    if stats["state"]["count"] == 0:
        raise EndoError(f"the train split has no window of {config.horizon + 1} consecutive tracked frames; "
                        "lower the horizon or check the tracking of the train sequences")
    cfg = {k: v for k, v in asdict(config).items() if k not in ("workers", "force")}
    doc = header(DATASET_SCHEMA, DATASET_SCHEMA_VERSION, cfg,
                 {"session": session_path, "camera": camera_file, "handeye": handeye_file})
    doc.update({
        "name": session.name,
        "splits": {name: [e.id for e in session.sequences_in(name)] for name in SPLITS},
        "specimen_split": session.split,
        "horizon": config.horizon,
        "size": config.size,
        "stats": stats,
        "shards": shards,
        "camera": camera.to_dict(),
        "camera_undistorted": undistorted_camera(camera, config.size).to_dict(),
        "handeye": {"T_marker_camera": handeye.T_marker_camera.tolist(), "time_offset_s": handeye.time_offset_s,
                    "path": str(Path(handeye_file.path).absolute()), "sha256": handeye_file.sha256},
        "scores": SCORES_NOTE,
        "skipped": [{"sequence": seq_id, "problem": problem} for seq_id, problem in _first_problems(skipped or [])],
    })
    return write_json(out_dir / "manifest.json", doc)

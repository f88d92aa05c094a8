"""External trajectory files: TUM files and COLMAP/GLOMAP sparse models, read and matched to dataset frames.

File conventions converted here, at the edge:

* TUM (Sturm et al. 2012): one pose per line ``t tx ty tz qx qy qz qw`` with the quaternion SCALAR-LAST, the pose
  ``T_world_camera`` in metres; ``#`` starts a comment. The writer is ``endocal.export.trajectory.write_tum``.
* COLMAP / GLOMAP ``images.txt`` / ``images.bin``: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` with the
  quaternion SCALAR-FIRST and the pose world-to-camera (``T_camera_world``), so it is inverted here. Unregistered
  images are simply absent. A frame's index is the last integer in its image name (``000123.png`` -> 123).
  Each sub-model (``sparse/0``, ``sparse/1``, ...) has its own gauge, so each is a separate segment, aligned alone.
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endocal.errors import EndoError
from endocal.export.trajectory import UNITS, unit_factor
from endocal.geometry import from_rt, invert, quat_to_matrix
from endocal.textfile import read_text


@dataclass
class Trajectory:
    """Estimated camera poses of one sequence: frame indices (M,), ``T_world_camera`` (M, 4, 4), segment id (M,)."""

    sequence: str
    frames: np.ndarray
    T_world_camera: np.ndarray
    segment: np.ndarray
    source: str = ""


# The header endo's TUM writer puts first (endocal.export.trajectory.write_tum), which names the positions' unit.
ENDO_TUM_HEADER = re.compile(r"#\s*timestamp tx ty tz qx qy qz qw \(T_world_camera, (\w+)\)\s*$")


def read_tum(path: str | os.PathLike, unit: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: times (M,) and ``T_world_camera`` (M, 4, 4, mm) (quaternion converted to scalar-first).

    ``unit`` is the unit of the file's positions; by default the one endo's own header names (``endo export
    trajectories --unit mm`` writes millimetres), else metres, the format's definition.
    """
    path = Path(path)
    lines = read_text(path, "trajectory").splitlines()
    if unit is None:
        named = ENDO_TUM_HEADER.match(lines[0].strip()) if lines else None
        unit = named.group(1) if named else "m"
        if unit not in UNITS:
            raise EndoError(f"{path}: its header names the unit {unit!r}, not one of {', '.join(UNITS)}; "
                            "rewrite the positions in m or mm")
    scale = 1.0 / unit_factor(unit)
    rows = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise EndoError(f"{path}:{number} is not a TUM line 't tx ty tz qx qy qz qw'; fix or remove it") from None
        if len(values) != 8:
            raise EndoError(f"{path}:{number} has {len(values)} values, a TUM line has 8 (t tx ty tz qx qy qz qw)")
        if not np.isfinite(values).all():
            raise EndoError(f"{path}:{number} holds a non-finite value (nan or inf); remove that pose, a frame "
                            "without one counts as not registered")
        rows.append(values)
    if not rows:
        raise EndoError(f"{path} holds no poses; export the trajectory in TUM format (t tx ty tz qx qy qz qw)")
    data = np.asarray(rows)
    try:
        R = quat_to_matrix(data[:, [7, 4, 5, 6]])
    except ValueError:
        raise EndoError(f"{path} has a zero quaternion; remove that pose") from None
    return data[:, 0], from_rt(R, data[:, 1:4] * scale)


def _colmap_pose(qvec_wxyz: np.ndarray, tvec: np.ndarray, path: Path, name: str) -> np.ndarray:
    """``T_world_camera`` from COLMAP's ``cam_from_world`` (scalar-first quaternion and translation) of image
    ``name`` in ``path``."""
    try:
        R_camera_world = quat_to_matrix(np.asarray(qvec_wxyz, dtype=np.float64))
    except ValueError:
        raise EndoError(f"{path}: image {name!r} has a zero or non-finite quaternion; remove that image or "
                        "re-export the model") from None
    return invert(from_rt(R_camera_world, np.asarray(tvec, np.float64)))


def _read_images_txt(path: Path) -> list[tuple[str, np.ndarray]]:
    out = []
    # Two lines per image, strictly alternating: the pose line and the 2-D points line (empty when no points).
    lines = [ln for ln in read_text(path, "COLMAP file").splitlines() if not ln.startswith("#")]
    i = 0
    while i < len(lines):
        parts = lines[i].split()
        if not parts:  # stray blank line (e.g. at the end of the file)
            i += 1
            continue
        try:
            q = np.array([float(v) for v in parts[1:5]])
            t = np.array([float(v) for v in parts[5:8]])
            if len(parts) < 10 or len(q) != 4 or len(t) != 3:
                raise ValueError
        except ValueError:
            raise EndoError(f"{path}: line '{lines[i][:60]}' is not an images.txt pose line "
                            "(IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)") from None
        name = " ".join(parts[9:])
        out.append((name, _colmap_pose(q, t, path, name)))
        i += 2
    return out


def _read_images_bin(path: Path) -> list[tuple[str, np.ndarray]]:
    data = path.read_bytes()
    poses = []
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        off = 8
        for _ in range(count):
            values = struct.unpack_from("<i7di", data, off)
            off += struct.calcsize("<i7di")
            end = data.index(b"\x00", off)
            name = data[off:end].decode("utf-8")
            off = end + 1
            (num_points,) = struct.unpack_from("<Q", data, off)
            off += 8 + 24 * num_points
            poses.append((name, np.array(values[1:5]), np.array(values[5:8])))
    except (struct.error, ValueError):
        raise EndoError(f"{path} is not a COLMAP images.bin (truncated or another format); re-export it") from None
    return [(name, _colmap_pose(q, t, path, name)) for name, q, t in poses]


def read_colmap_images(model_dir: str | os.PathLike) -> list[tuple[str, np.ndarray]]:
    """Registered images of one COLMAP/GLOMAP model folder: ``[(name, T_world_camera)]`` (images.bin preferred)."""
    model_dir = Path(model_dir)
    if (model_dir / "images.bin").is_file():
        return _read_images_bin(model_dir / "images.bin")
    if (model_dir / "images.txt").is_file():
        return _read_images_txt(model_dir / "images.txt")
    raise EndoError(f"{model_dir} has neither images.bin nor images.txt; point to a COLMAP/GLOMAP sparse model")


def frame_index(name: str) -> int:
    """Frame index encoded in an image name: the last integer of its stem (``seq/frame_000123.png`` -> 123)."""
    numbers = re.findall(r"\d+", Path(name).stem)
    if not numbers:
        raise EndoError(f"image name {name!r} holds no frame number; name images by frame index (000123.png)")
    return int(numbers[-1])


def model_folders(root: str | os.PathLike) -> list[Path]:
    """Sub-model folders of a reconstruction: ``root/sparse/N``, ``root/N`` or ``root`` itself, in numeric order."""
    root = Path(root)
    for base in (root / "sparse", root):
        subs = sorted((p for p in base.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name)) \
            if base.is_dir() else []
        subs = [p for p in subs if (p / "images.bin").is_file() or (p / "images.txt").is_file()]
        if subs:
            return subs
    for base in (root / "sparse", root):
        if (base / "images.bin").is_file() or (base / "images.txt").is_file():
            return [base]
    return []


def read_colmap_trajectory(root: str | os.PathLike, sequence: str, n_frames: int) -> Trajectory:
    """All sub-models of a COLMAP/GLOMAP reconstruction of one sequence as one segmented trajectory.

    Frames named in several sub-models keep the first (lowest-numbered) model's pose.
    """
    frames, poses, segments = [], [], []
    seen: set[int] = set()
    folders = model_folders(root)
    if not folders:
        raise EndoError(f"{root} holds no COLMAP/GLOMAP model (sparse/N/images.bin|txt); run the mapper first")
    for seg, folder in enumerate(folders):
        for name, T in read_colmap_images(folder):
            idx = frame_index(name)
            if idx in seen:
                continue
            if not 0 <= idx < n_frames:
                raise EndoError(f"{folder}: image {name!r} is frame {idx}, but sequence {sequence} has {n_frames} "
                                "frames; name images by their index in the dataset shard")
            seen.add(idx)
            frames.append(idx)
            poses.append(T)
            segments.append(seg)
    order = np.argsort(frames)
    return Trajectory(sequence, np.asarray(frames, np.int64)[order], np.asarray(poses).reshape(-1, 4, 4)[order],
                      np.asarray(segments, np.int64)[order], source=str(root))


def match_times(stamps: np.ndarray, frame_times: np.ndarray, how: str = "auto") -> np.ndarray:
    """Frame index of each TUM time stamp: by time (nearest frame within a quarter period) or by integer index.

    ``how="auto"`` uses time when every stamp lies within a quarter frame period of a frame time, else index when
    every stamp is an integer frame number, and fails with a message otherwise.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    frame_times = np.asarray(frame_times, dtype=np.float64)
    n = len(frame_times)
    period = float(np.median(np.diff(frame_times))) if n > 1 else 1.0
    nearest = np.clip(np.searchsorted(frame_times, stamps), 1, max(n - 1, 1))
    left = np.abs(stamps - frame_times[nearest - 1])
    right = np.abs(stamps - frame_times[np.minimum(nearest, n - 1)])
    by_time = np.where(left <= right, nearest - 1, nearest)
    time_ok = bool(np.all(np.minimum(left, right) <= 0.25 * period))
    index_ok = bool(np.all(np.abs(stamps - np.round(stamps)) < 1e-6) and np.all((stamps >= 0) & (stamps < n)))
    if how == "time" or (how == "auto" and time_ok):
        if not time_ok:
            raise EndoError("trajectory time stamps do not match the sequence's frame times; use --match index")
        return by_time.astype(np.int64)
    if how in ("index", "auto") and index_ok:
        return np.round(stamps).astype(np.int64)
    raise EndoError("trajectory time stamps match neither the frame times (capture clock, s) nor frame indices "
                    f"0..{n - 1}; write one of them in the first column")


def discover(root: str | os.PathLike) -> dict[str, Path]:
    """Trajectories in a folder: ``<sequence>.txt`` (TUM) and ``<sequence>/`` (COLMAP/GLOMAP model), by sequence id."""
    root = Path(root)
    if root.is_file():
        raise EndoError(f"--trajectories {root} is a file; give the folder that holds its <sequence>.txt (TUM) files "
                        "or <sequence>/sparse models")
    if not root.is_dir():
        raise EndoError(f"trajectory folder {root} does not exist")
    found: dict[str, Path] = {}
    for p in sorted(root.iterdir()):
        if p.is_file() and p.suffix in (".txt", ".tum"):
            found[p.stem] = p
        elif p.is_dir() and model_folders(p):
            found[p.name] = p
    return found


def trajectory_files(path: Path) -> dict[str, Path]:
    """The files a discovered trajectory's poses are read from, by a name for an artifact's inputs: the TUM file, or
    each model folder's images file (``sparse/N``: the one ``read_colmap_images`` reads)."""
    if not path.is_dir():
        return {path.name: path}
    files = {}
    for folder in model_folders(path):
        images = folder / "images.bin" if (folder / "images.bin").is_file() else folder / "images.txt"
        files[images.relative_to(path).as_posix()] = images
    return files


def load_trajectory(path: Path, sequence: str, frame_times: np.ndarray, match: str = "auto") -> Trajectory:
    """Read one discovered trajectory (TUM file or COLMAP/GLOMAP folder) and match it to the sequence's frames."""
    if path.is_dir():
        return read_colmap_trajectory(path, sequence, len(frame_times))
    stamps, T = read_tum(path)
    frames = match_times(stamps, frame_times, match)
    frames, first = np.unique(frames, return_index=True)
    return Trajectory(sequence, frames, T[first], np.zeros(len(frames), np.int64), source=str(path))

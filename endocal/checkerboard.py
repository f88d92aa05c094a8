"""Checkerboard: board geometry, corner detection in images and videos, and selection of calibration views.

A board is described by its INNER corners, ``cols x rows`` (OpenCV's ``patternSize``), and its square side in mm.
The board frame has its origin at the first inner corner, x along the ``cols`` direction, y along ``rows``, z into
the board, away from a camera that sees its printed side (z = x cross y; z = 0 on it); ``BoardSpec.object_points``
lists corners row by row, in the order ``findChessboardCornersSB`` returns them: corner 0 is the one whose outer
diagonal square is white (see ``endocal.sim.board_render``). When ``cols + rows`` is odd that fixes the order;
otherwise the board is symmetric under a half turn and the order is only known up to it (harmless for intrinsics).
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from endocal.camera import FovCircle
from endocal.errors import EndoError
from endocal.geometry import angle_between
from endocal.textfile import cv_path

if TYPE_CHECKING:
    from endocal.boards import Board

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# A corner farther than this share of the local square size from where its 3 x 3 neighbourhood puts it was misplaced
# by the detector (``grid_residuals``). Measured: real laparoscope detections (tests/data, 14 x 10) at most 0.073,
# exact projections through the demo lens 0.009, corners the detector put 1.9-8.7 px from the truth 0.14-0.80.
GRID_TOLERANCE = 0.12


@dataclass(frozen=True)
class BoardSpec:
    """A checkerboard of ``cols`` x ``rows`` inner corners with squares of ``square_mm`` millimetres; its corners
    are ordered row by row in the board frame (``object_points``), as OpenCV's detector returns them."""

    cols: int
    rows: int
    square_mm: float

    def __post_init__(self) -> None:
        """Refuse boards no calibration can use."""
        if self.cols < 2 or self.rows < 2:
            raise EndoError(f"board {self.cols}x{self.rows} needs at least 2x2 inner corners")
        if not 0 < self.square_mm < 1e4:  # NaN and inf fail too; 10 m squares are no calibration board
            raise EndoError(f"board square size must be a positive number of mm below 10000, got {self.square_mm}")

    @classmethod
    def parse(cls, text: str, square_mm: float) -> BoardSpec:
        """A board from an inner-corner size string such as ``"9x6"`` (cols x rows)."""
        m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text)
        if not m:
            raise EndoError(f"board size {text!r} not understood; give inner corners as COLSxROWS, e.g. 9x6")
        return cls(int(m.group(1)), int(m.group(2)), float(square_mm))

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's ``patternSize`` (inner corners per row, per column)."""
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        """Number of inner corners, ``cols * rows``."""
        return self.cols * self.rows

    @property
    def text(self) -> str:
        """The ``--board`` string of this board (inner corners; the square side is given apart)."""
        return f"{self.cols}x{self.rows}"

    def object_points(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Corner positions (cols*rows, 3) float64 in the board frame (mm, z = 0), row by row along x; with ``ids``
        only those corners."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        points = np.stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(i.size)], 1)
        return points if ids is None else points[np.asarray(ids, dtype=np.int64)]

    def detect(self, image: np.ndarray, fov: FovCircle | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """``(ids, corners)`` of the whole board in an image (``detect_corners``; ids 0..n-1), or None."""
        corners = detect_corners(image, self, fov)
        return None if corners is None else (np.arange(self.n_corners), corners)

    @property
    def orientation_unique(self) -> bool:
        """True when the corner order is fixed by the colours (``cols + rows`` odd); otherwise a detection is only
        known up to a half turn of the board, which is harmless for intrinsics but flips board poses."""
        return (self.cols + self.rows) % 2 == 1

    def to_dict(self) -> dict[str, float]:
        """``{cols, rows, square_mm}`` as stored in truth.json and handeye configs."""
        return {"cols": self.cols, "rows": self.rows, "square_mm": self.square_mm}


@dataclass(frozen=True)
class Detection:
    """The board's corners found in one frame: ``corners`` (N, 2) float32 pixels of the board's corners ``ids``
    (None: all of them, in ``object_points`` order)."""

    index: int
    time_s: float
    corners: np.ndarray
    sharpness: float
    name: str = ""
    ids: np.ndarray | None = None

    @property
    def corner_ids(self) -> np.ndarray:
        """The ids of ``corners`` (indices into the board's ``object_points``)."""
        return np.arange(len(self.corners)) if self.ids is None else self.ids


def gray_image(image: np.ndarray) -> np.ndarray:
    """A BGR image as OpenCV's grey; a grey image as it is."""
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def _orient(gray: np.ndarray, corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Corners in ``object_points`` order: reverse them when corner 0's outer diagonal square is the dark one."""
    import cv2

    if not board.orientation_unique:
        return corners
    c = corners.reshape(board.rows, board.cols, 2)
    first = c[0, 0] - 0.5 * (c[0, 1] - c[0, 0]) - 0.5 * (c[1, 0] - c[0, 0])
    last = c[-1, -1] + 0.5 * (c[-1, -1] - c[-1, -2]) + 0.5 * (c[-1, -1] - c[-2, -1])
    img = gray.astype(np.float32)
    level_first = float(cv2.getRectSubPix(img, (3, 3), tuple(map(float, first))).mean())
    level_last = float(cv2.getRectSubPix(img, (3, 3), tuple(map(float, last))).mean())
    return corners if level_first >= level_last else corners[::-1].copy()


def detect_corners(image: np.ndarray, board: BoardSpec, fov: FovCircle | None = None,
                   detect_width: int = 800) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 2) float32 of ``board`` in a BGR or grey image, or None if not found whole.

    ``findChessboardCornersSB`` (Duda & Frese 2018) runs first; the classic ``findChessboardCorners`` is the
    fallback; both are refined by ``cornerSubPix`` on the full-resolution image. Images wider than twice
    ``detect_width`` are searched at an integer reduction (the search, not the refinement, is what costs time on HD
    frames). A detection with any corner, or any square of its outer ring, outside ``fov`` is rejected (the rim of
    an endoscope image is unreliable), and so is one with a corner off the grid its neighbours make
    (``grid_residuals`` above ``GRID_TOLERANCE``: the detector sometimes misplaces one corner by part of a square).
    """
    import cv2

    gray = gray_image(image)
    factor = max(1, gray.shape[1] // detect_width)
    small = gray if factor == 1 else cv2.resize(gray, None, fx=1 / factor, fy=1 / factor, interpolation=cv2.INTER_AREA)
    found, corners = cv2.findChessboardCornersSB(small, board.pattern_size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    classic = False
    if not found:
        found, corners = cv2.findChessboardCorners(
            small, board.pattern_size,
            flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
        if not found:
            return None
        classic = True
    # Pixel centres sit at integer coordinates, so an area reduction by f maps x_small to (x_small + 0.5) f - 0.5.
    corners = (np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2) + 0.5) * factor - 0.5
    if corners.shape[0] != board.n_corners:
        return None
    # Both detectors leave a bias on foreshortened, distorted squares (SB's ~0.1 px inward pull costs ~0.3 % of
    # the focal length on synthetic truth); the gradient-orthogonality refinement of cornerSubPix removes it. Its
    # half-window (0.4 x the corner spacing) must not reach a neighbouring corner, or the refinement jumps to it.
    c = corners.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(c, axis=0), axis=2).min(), np.linalg.norm(np.diff(c, axis=1), axis=2).min())
    half = int(np.clip(0.4 * spacing, 2, 11))
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)).reshape(-1, 2)
    if classic:
        corners = _orient(gray, corners, board)
    if grid_residuals(corners, board.rows, board.cols).max(initial=0.0) > GRID_TOLERANCE:
        return None
    if fov is not None:
        # The outer ring of squares (one spacing beyond the corner grid) must lie inside the FOV too: where it is
        # cut by the rim, the black surround next to the white margin mimics a row of squares and the detector can
        # return a grid shifted by one row.
        g = corners.reshape(board.rows, board.cols, 2)
        ring = np.concatenate([g.reshape(-1, 2), 2 * g[0] - g[1], 2 * g[-1] - g[-2], 2 * g[:, 0] - g[:, 1],
                               2 * g[:, -1] - g[:, -2]])
        if np.any(np.hypot(ring[:, 0] - fov.cx, ring[:, 1] - fov.cy) > fov.radius):
            return None
    return corners


def grid_residuals(corners: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) distance of each corner from where the homography of the other 8 corners of its 3 x 3 block
    (the block centred on it, moved inwards at the border) puts it, over the block's mean corner spacing.

    A lens bends the grid, but over two squares a homography follows it (exact projections through the demo lens:
    at most 0.009); a corner the detector put a fraction of a square off breaks it. Zeros for boards under 3 x 3.
    """
    import cv2

    out = np.zeros((rows, cols))
    if rows < 3 or cols < 3:
        return out
    grid = np.asarray(corners, dtype=np.float64).reshape(rows, cols, 2)
    jj, ii = np.meshgrid(np.arange(3.0), np.arange(3.0))
    unit = np.stack([jj.ravel(), ii.ravel()], 1)
    for r in range(rows):
        for c in range(cols):
            r0, c0 = min(max(r - 1, 0), rows - 3), min(max(c - 1, 0), cols - 3)
            block = grid[r0:r0 + 3, c0:c0 + 3]
            k = (r - r0) * 3 + (c - c0)
            others = np.delete(np.arange(9), k)
            H, _ = cv2.findHomography(unit[others], block.reshape(9, 2)[others], 0)
            if H is None:
                out[r, c] = np.inf
                continue
            p = H @ np.array([unit[k, 0], unit[k, 1], 1.0])
            spacing = np.mean(np.r_[np.linalg.norm(np.diff(block, axis=0), axis=2).ravel(),
                                    np.linalg.norm(np.diff(block, axis=1), axis=2).ravel()])
            out[r, c] = np.linalg.norm(p[:2] / p[2] - block.reshape(9, 2)[k]) / max(spacing, 1e-9)
    return out


def corner_sharpness(image: np.ndarray, corners: np.ndarray) -> float:
    """Variance of the Laplacian over the corners' bounding box (Pech-Pacheco et al. 2000): higher is sharper."""
    import cv2

    gray = gray_image(image)
    h, w = gray.shape
    x0, y0 = np.floor(corners.min(0)).astype(int)
    x1, y1 = np.ceil(corners.max(0)).astype(int)
    roi = gray[max(y0, 0) : min(y1 + 1, h), max(x0, 0) : min(x1 + 1, w)]
    if roi.size < 9:
        return 0.0
    return float(cv2.Laplacian(roi, cv2.CV_64F).var())


def _detect_frames(frames: Iterable[tuple[int, float, np.ndarray | None, str]], board: Board, fov: FovCircle | None,
                   progress_callback: Callable[[int], None] | None, threads: int | None) -> list[Detection]:
    """The detections of ``frames``, ``(index, time, image or None to skip, name)`` in order, searched on
    ``threads`` threads (default: the usable cores) while the next frames are read: OpenCV's detectors release the
    GIL. At most two frames a thread wait in memory; ``progress_callback(index)`` as each frame's search ends."""
    from concurrent.futures import ThreadPoolExecutor

    from endocal.pools import opencv_single_threaded, usable_cores

    def search(index: int, time_s: float, image: np.ndarray | None, name: str) -> Detection | None:
        found = None if image is None else board.detect(image, fov)
        if found is None:
            return None
        ids, corners = found
        return Detection(index, float(time_s), corners, corner_sharpness(image, corners), name, ids)

    workers = threads or usable_cores()
    detections: list[Detection] = []
    pending: deque = deque()

    def collect() -> None:
        index, future = pending.popleft()
        if (found := future.result()) is not None:
            detections.append(found)
        if progress_callback is not None:
            progress_callback(index)

    with opencv_single_threaded(), ThreadPoolExecutor(workers) as pool:
        for index, time_s, image, name in frames:
            pending.append((index, pool.submit(search, index, time_s, image, name)))
            while len(pending) > 2 * workers:
                collect()
        while pending:
            collect()
    return detections


def detect_in_video(reader: Iterable[tuple[int, float, np.ndarray]], board: Board, fov: FovCircle | None,
                    progress_callback: Callable[[int], None] | None = None, every: int = 1,
                    threads: int | None = None) -> list[Detection]:
    """Detect the board in every ``every``-th frame of a ``VideoReader`` on ``threads`` threads (``_detect_frames``;
    the same detections as one at a time); ``progress_callback(index)`` per frame."""
    if every < 1:
        raise EndoError(f"the frame step must be at least 1, got {every}")
    # A reader that decodes every frame into one buffer would overwrite frames still being searched.
    fresh = (lambda frame: frame.copy()) if getattr(reader, "reuse_buffer", False) else (lambda frame: frame)
    frames = ((index, time_s, fresh(frame) if index % every == 0 else None, "") for index, time_s, frame in reader)
    return _detect_frames(frames, board, fov, progress_callback, threads)


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder in natural name order: numbers compare by value (``frame_2`` before ``frame_10``), as
    a frame-times file's rows follow them; zero-padded names keep their plain order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EndoError(f"{folder} is not a folder of images")

    def natural(path: Path) -> tuple[list[tuple[int, int | str]], str]:
        parts = [(0, int(part)) if re.fullmatch(r"[0-9]+", part) else (1, part)
                 for part in re.split(r"([0-9]+)", path.name) if part]
        return parts, path.name

    paths = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural)
    if not paths:
        raise EndoError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return paths


def read_image(path: Path) -> np.ndarray:
    """A BGR image from disk (EndoError if it cannot be read)."""
    import cv2

    image = cv2.imread(cv_path(path, "image"), cv2.IMREAD_COLOR)
    if image is None:
        raise EndoError(f"cannot read image {path}; is it a PNG/JPEG/TIFF?")
    return image


def check_same_size(path: Path, image: np.ndarray, first_path: Path, first: np.ndarray) -> None:
    """EndoError unless ``image`` (read from ``path``) has the size of ``first``, the folder's first image."""
    if image.shape[:2] != first.shape[:2]:
        raise EndoError(f"{path.name} is {image.shape[1]}x{image.shape[0]} px but {first_path.name}, the folder's "
                        f"first image, is {first.shape[1]}x{first.shape[0]}; a recording's images are one size")


def detect_in_images(paths: Sequence[Path], board: Board, fov: FovCircle | None,
                     progress_callback: Callable[[int], None] | None = None, every: int = 1,
                     threads: int | None = None) -> tuple[list[Detection], tuple[int, int]]:
    """Detect the board in every ``every``-th of the image files (all the same size; a detection's index is its
    position in ``paths``) on ``threads`` threads (``_detect_frames``); returns the detections and the image size
    (w, h)."""
    if every < 1:
        raise EndoError(f"the frame step must be at least 1, got {every}")
    if not paths:
        raise EndoError("no images given")
    first = read_image(paths[0])

    def images() -> Iterator[tuple[int, float, np.ndarray, str]]:
        for index in range(0, len(paths), every):
            image = first if index == 0 else read_image(paths[index])
            check_same_size(paths[index], image, paths[0], first)
            yield index, float("nan"), image, paths[index].name

    # The images stepped over count as done.
    report = None if progress_callback is None else (
        lambda index: progress_callback(min(index + every, len(paths)) - 1))
    return _detect_frames(images(), board, fov, report, threads), (first.shape[1], first.shape[0])


def board_normal_from_corners(board: Board, corners: np.ndarray, image_size: tuple[int, int],
                              ids: np.ndarray | None = None) -> np.ndarray:
    """Approximate unit board normal (3,) in the camera frame, from the plane homography and a nominal K.

    Zhang (2000), section 3.1: with H = K [r1 r2 t], r1 x r2 is the normal. The nominal K (focal = image width,
    centre = image centre) is only used to rank views by orientation, not for calibration. ``ids``: the corners'
    ids (default: all, in order).
    """
    import cv2

    w, h = image_size
    K = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1.0]])
    H, _ = cv2.findHomography(board.object_points(ids)[:, :2], corners.astype(np.float64), 0)
    if H is None:
        return np.array([0.0, 0.0, 1.0])
    B = np.linalg.solve(K, H)
    r1 = B[:, 0] / np.linalg.norm(B[:, 0])
    r2 = B[:, 1] / np.linalg.norm(B[:, 1])
    n = np.cross(r1, r2)
    n /= np.linalg.norm(n)
    return n if n[2] >= 0 else -n


def _dense_corners(detections: Sequence[Detection]) -> np.ndarray:
    """Corners of every detection (n, max id + 1, 2) by id, NaN where a view lacks a corner."""
    size = 1 + max(int(d.corner_ids.max()) for d in detections)
    dense = np.full((len(detections), size, 2), np.nan)
    for k, d in enumerate(detections):
        dense[k, d.corner_ids] = d.corners
    return dense


def select_views(detections: Sequence[Detection], image_size: tuple[int, int], max_views: int = 40,
                 board: Board | None = None, grid: tuple[int, int] = (8, 6),
                 min_relative_sharpness: float = 0.3, duplicate_px: float | None = None) -> list[int]:
    """Indices (into ``detections``) of at most ``max_views`` views worth calibrating with; deterministic.

    1. Sharp: drop views whose Laplacian variance is below ``min_relative_sharpness`` x the median (motion blur).
    2. Not duplicated: a view whose mean distance over the corners it shares with a sharper kept view is under
       ``duplicate_px`` (default 1% of the image diagonal) is the same view again.
    3. Spread: greedily add the view that covers most still-empty cells of a ``grid`` over the image, plus the most
       new board orientation (angle of its normal to the nearest chosen one, in units of 20 degrees), with the
       sharpness as tie-break. The result is sorted by frame order.
    """
    if not detections:
        return []
    w, h = image_size
    sharp = np.array([d.sharpness for d in detections])
    keep = np.flatnonzero(sharp >= min_relative_sharpness * np.median(sharp))
    threshold = duplicate_px if duplicate_px is not None else 0.01 * float(np.hypot(w, h))
    order = keep[np.lexsort((keep, -sharp[keep]))]
    all_corners = _dense_corners(detections)
    unique: list[int] = []
    for i in order:
        gap = np.linalg.norm(all_corners[unique] - all_corners[i], axis=2)
        shared = np.isfinite(gap)
        distance = np.where(shared, gap, 0.0).sum(1) / np.maximum(shared.sum(1), 1)
        if not np.any((distance < threshold) & (shared.sum(1) >= 4)):
            unique.append(int(i))
    if len(unique) <= max_views:
        return sorted(unique)
    gx, gy = grid
    cells = []
    for i in unique:
        c = detections[i].corners
        ix = np.clip((c[:, 0] / w * gx).astype(int), 0, gx - 1)
        iy = np.clip((c[:, 1] / h * gy).astype(int), 0, gy - 1)
        cells.append(set((iy * gx + ix).tolist()))
    if board is None:
        normals = np.tile([0.0, 0.0, 1.0], (len(unique), 1))
    else:
        normals = np.array([board_normal_from_corners(board, detections[i].corners, image_size,
                                                      detections[i].corner_ids) for i in unique])
    sharp_u = sharp[unique] / sharp[unique].max()
    chosen = [0]
    covered = set(cells[0])
    min_angle = angle_between(normals, normals[0])
    while len(chosen) < max_views:
        best, best_score = -1, -np.inf
        for k in range(len(unique)):
            if k in chosen:
                continue
            score = len(cells[k] - covered) / (gx * gy) + min(min_angle[k] / np.deg2rad(20.0), 1.0) + 1e-3 * sharp_u[k]
            if score > best_score:
                best, best_score = k, score
        chosen.append(best)
        covered |= cells[best]
        min_angle = np.minimum(min_angle, angle_between(normals, normals[best]))
    return sorted(unique[k] for k in chosen)

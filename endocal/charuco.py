"""ChArUco boards: geometry, the marker bit patterns, and detection of identified corners (partial views count).

A ChArUco board (Garrido-Jurado et al., Pattern Recognition 2014; OpenCV's ``cv2.aruco.CharucoBoard``) is a
chessboard of ``squares_x`` x ``squares_y`` squares with an ArUco marker in every white square. Each detected marker
names the chessboard corners around it, so a view that shows only part of the board still gives identified corners,
and corners can be found right up to the rim of an endoscope's field of view.

Board frame (OpenCV >= 4.6 layout): origin at the board's outer top-left corner, x along a row of squares, y down
the rows, z into the board; square (i, j) spans ``[i, i+1] x [j, j+1]`` square sides and is black when ``i + j`` is
even (``black_parity``; OpenCV's legacy layout, boards printed before 4.6, starts with a white square where the
number of rows is even: the ``:legacy`` suffix); chessboard corner ``id`` (0 .. (squares_x-1)(squares_y-1) - 1) sits at
``((id % (squares_x-1)) + 1, (id // (squares_x-1)) + 1) * square_mm``; markers fill the white squares row by row with
ids 0, 1, 2, ... and a margin of ``(square_mm - marker_mm) / 2`` on each side.
"""

from __future__ import annotations

import functools
import re
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from endocal.camera import FovCircle
from endocal.errors import EndoError

# A corner whose refinement window reaches past the rim of the FOV is pulled by the black surround.
RIM_MARGIN_PX = 3.0
MIN_CORNERS = 6


def mm_text(value: float) -> str:
    """A length as written in a board string: every digit it has (``:g`` rounds to six, so the text of a 2.1234567 mm
    board would describe another board), no trailing zeros (3, not 3.0)."""
    return np.format_float_positional(float(value), trim="-")


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_mm``, markers of ``marker_mm`` from
    the OpenCV predefined dictionary ``dictionary`` (e.g. ``DICT_5X5_100``), in OpenCV's legacy layout with
    ``legacy``."""

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str
    legacy: bool = False

    def __post_init__(self) -> None:
        import cv2

        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise EndoError(f"unknown ArUco dictionary {self.dictionary!r}; use one of OpenCV's, e.g. DICT_5X5_100")
        if self.squares_x < 3 or self.squares_y < 3:
            raise EndoError(f"ChArUco board {self.squares_x}x{self.squares_y} needs at least 3x3 squares")
        if not 0 < self.marker_mm < self.square_mm:
            raise EndoError(f"ChArUco marker side {self.marker_mm} mm must be positive and smaller than the square "
                            f"side {self.square_mm} mm")
        n_markers = (self.squares_x * self.squares_y) // 2
        size = cv_dictionary(self.dictionary).bytesList.shape[0]
        if n_markers > size:
            raise EndoError(f"a {self.squares_x}x{self.squares_y} board needs {n_markers} markers but "
                            f"{self.dictionary} has {size}; choose a larger dictionary")

    @classmethod
    def parse(cls, text: str) -> CharucoSpec:
        """A board from ``charuco:SXxSY:SQUARE_MM:MARKER_MM:DICT[:legacy]`` (e.g.
        ``charuco:11x8:3.0:2.2:DICT_5X5_100``)."""
        m = re.fullmatch(r"\s*charuco:(\d+)[xX](\d+):([0-9.]+):([0-9.]+):(\w+?)(:legacy)?\s*", text,
                         flags=re.IGNORECASE)
        if not m:
            raise EndoError(f"ChArUco board {text!r} not understood; give charuco:SQUARESxSQUARES:SQUARE_MM:"
                            "MARKER_MM:DICTIONARY[:legacy], e.g. charuco:11x8:3.0:2.2:DICT_5X5_100")
        try:
            square, marker = float(m.group(3)), float(m.group(4))
        except ValueError:
            raise EndoError(f"ChArUco board {text!r}: square and marker sides must be numbers (mm)") from None
        return cls(int(m.group(1)), int(m.group(2)), square, marker, m.group(5).upper(), m.group(6) is not None)

    @property
    def text(self) -> str:
        """The ``--board`` string of this board."""
        return (f"charuco:{self.squares_x}x{self.squares_y}:{mm_text(self.square_mm)}:{mm_text(self.marker_mm)}:"
                f"{self.dictionary}{':legacy' if self.legacy else ''}")

    @property
    def black_parity(self) -> int:
        """Square (i, j) is black when ``(i + j) % 2`` equals this: 0, or 1 on a legacy board with an even number of
        rows (OpenCV's ``setLegacyPattern``). Markers fill the other squares, numbered row by row."""
        return int(self.legacy and self.squares_y % 2 == 0)

    @property
    def n_corners(self) -> int:
        """Number of chessboard corners, ``(squares_x - 1) * (squares_y - 1)``."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def orientation_unique(self) -> bool:
        """Always True: the markers identify every corner."""
        return True

    def object_points(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Corner positions (N, 3) float64 in the board frame (mm, z = 0) of corners ``ids`` (default: all)."""
        ids = np.arange(self.n_corners) if ids is None else np.asarray(ids, dtype=np.int64).ravel()
        per_row = self.squares_x - 1
        return np.stack([(ids % per_row + 1) * self.square_mm, (ids // per_row + 1) * self.square_mm,
                         np.zeros(ids.size)], 1)

    def to_dict(self) -> dict[str, Any]:
        """``{type, squares_x, squares_y, square_mm, marker_mm, dictionary, legacy}`` as stored in camera.json."""
        return {"type": "charuco", "squares_x": self.squares_x, "squares_y": self.squares_y,
                "square_mm": self.square_mm, "marker_mm": self.marker_mm, "dictionary": self.dictionary,
                "legacy": self.legacy}

    def marker_bits(self) -> np.ndarray:
        """Marker cell colours (n_markers, k+2, k+2) bool, True = white, border cells included, row 0 at the top."""
        import cv2

        d = cv_dictionary(self.dictionary)
        n = (self.squares_x * self.squares_y) // 2
        k = d.markerSize
        cells = np.zeros((n, k + 2, k + 2), bool)
        for i in range(n):
            cells[i, 1:-1, 1:-1] = cv2.aruco.Dictionary_getBitsFromByteList(d.bytesList[i:i + 1], k) > 0
        return cells

    def detect(self, image: np.ndarray, fov: FovCircle | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """``(ids, corners)`` of the board in an image (see ``detect_charuco``), or None."""
        return detect_charuco(image, self, fov)


@functools.lru_cache(maxsize=8)
def cv_dictionary(name: str) -> Any:
    """OpenCV's predefined ArUco dictionary called ``name``."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


_PER_THREAD = threading.local()


def _detector(spec: CharucoSpec) -> tuple[Any, Any]:
    """The OpenCV board and ``CharucoDetector`` of ``spec``, one per thread: detection runs on several threads
    (``endocal.checkerboard._detect_frames``) and OpenCV does not promise that one detector object may be shared."""
    detectors = _PER_THREAD.__dict__.setdefault("detectors", {})
    if spec not in detectors:
        detectors[spec] = _new_detector(spec)
    return detectors[spec]


def _new_detector(spec: CharucoSpec) -> tuple[Any, Any]:
    import cv2

    board = cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_mm, spec.marker_mm,
                                   cv_dictionary(spec.dictionary))
    board.setLegacyPattern(spec.legacy)
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel marker corners make the per-corner local homographies, and so the chessboard-corner start points,
    # more accurate under strong lens distortion.
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    charuco = cv2.aruco.CharucoParameters()
    # A corner next to one detected marker only (minMarkers 1) is often misplaced: on rendered fisheye partial views
    # 58 of 334 such corners were over 1 px off, up to 8 px, against none over 1.31 px of those next to two. Few of
    # them have enough trusted neighbours for a local-grid check, and the rim coverage they add costs more than it
    # gives: the mapping error over the FOV doubled with them (0.17 against 0.08 px mean).
    charuco.minMarkers = 2
    return board, cv2.aruco.CharucoDetector(board, charuco, params)


def detect_charuco(image: np.ndarray, spec: CharucoSpec,
                   fov: FovCircle | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Identified chessboard corners of a ChArUco board in a BGR or grey image: ``(ids (N,) int64, corners (N, 2)
    float32 px)`` sorted by id, or None when fewer than ``MIN_CORNERS`` (or only collinear ones) are found.

    OpenCV's ``CharucoDetector`` finds the markers, interpolates each corner from its neighbouring markers by a local
    homography and refines it with ``cornerSubPix``. Corners within ``RIM_MARGIN_PX`` of the rim of ``fov`` (or
    outside it) are dropped, not the whole view: partial views are what ChArUco is for.
    """
    from endocal.checkerboard import gray_image

    board, detector = _detector(spec)
    corners, ids, _, _ = detector.detectBoard(gray_image(image))
    if ids is None or len(ids) == 0:
        return None
    ids = np.asarray(ids, dtype=np.int64).ravel()
    corners = np.asarray(corners, dtype=np.float32).reshape(-1, 2)
    if fov is not None:
        inside = np.hypot(corners[:, 0] - fov.cx, corners[:, 1] - fov.cy) <= fov.radius - RIM_MARGIN_PX
        ids, corners = ids[inside], corners[inside]
    order = np.argsort(ids)
    ids, corners = ids[order], corners[order]
    if ids.size < MIN_CORNERS or board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None
    return ids, corners

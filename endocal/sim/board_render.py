"""Exact analytic rendering of a checkerboard seen through a calibrated lens.

Each (supersampled) pixel is unprojected once through the exact lens model (``CameraModel.unproject``, the inverse
of OpenCV's projection), and every frame intersects those fixed rays with the board plane: a sample's colour is the
square it hits. So corners land exactly where ``CameraModel.project`` (= ``cv2.projectPoints``) puts them, up to the
anti-aliasing of ``supersample`` x ``supersample`` samples per pixel, and rendered views have known ground truth.

Board layout (matching ``endocal.checkerboard.BoardSpec.object_points``): inner corner (i, j) sits at
``(i * square, j * square, 0)`` in the board frame; the outer square at the first corner's end of the board (the
square diagonally before corner 0) is white, so the two diagonal neighbours of corner 0 are white and the pattern's
far corner square is black when ``cols + rows`` is odd (which makes the corner order unambiguous, as OpenCV's
``findChessboardCornersSB`` reports it); the ``(cols + 1) x (rows + 1)`` squares have a white margin one square
wide.
"""

from __future__ import annotations

import numpy as np

from endocal.camera import CameraModel
from endocal.charuco import CharucoSpec
from endocal.checkerboard import BoardSpec

WHITE_LEVEL = 215.0
BLACK_LEVEL = 25.0


def checkerboard_pattern(board: BoardSpec, x_board: np.ndarray, y_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(black, on_board)`` masks of board-frame points (mm): the checkerboard layout of the module docstring."""
    sq = np.float32(board.square_mm)
    ix = np.floor(x_board / sq).astype(np.int64)
    iy = np.floor(y_board / sq).astype(np.int64)
    on_pattern = (ix >= -1) & (ix <= board.cols - 1) & (iy >= -1) & (iy <= board.rows - 1)
    on_board = (ix >= -2) & (ix <= board.cols) & (iy >= -2) & (iy <= board.rows)
    return on_pattern & ((ix + iy) % 2 != 0), on_board


def charuco_pattern(board: CharucoSpec, x_board: np.ndarray, y_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(black, on_board)`` masks of board-frame points (mm) on a ChArUco board (``endocal.charuco`` layout): black
    squares where ``(i + j) % 2`` is the board's ``black_parity``, each white square's marker cells from the
    dictionary, a white margin one square wide."""
    sq = np.float32(board.square_mm)
    ix = np.floor(x_board / sq).astype(np.int64)
    iy = np.floor(y_board / sq).astype(np.int64)
    nx, ny = board.squares_x, board.squares_y
    on_pattern = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    on_board = (ix >= -1) & (ix <= nx) & (iy >= -1) & (iy <= ny)
    black = on_pattern & ((ix + iy) % 2 == board.black_parity)
    cells = board.marker_bits()
    k = cells.shape[1]
    margin = np.float32(0.5 * (board.square_mm - board.marker_mm))
    cell = np.float32(board.marker_mm / k)
    # Column and row of the cell inside the square's marker; outside the marker they fall outside 0..k-1.
    cx = np.floor((x_board - ix * sq - margin) / cell).astype(np.int64)
    cy = np.floor((y_board - iy * sq - margin) / cell).astype(np.int64)
    in_marker = on_pattern & ~black & (cx >= 0) & (cx < k) & (cy >= 0) & (cy < k)
    # White squares are numbered row by row (they alternate, so the count before square n of the row-major order is
    # n // 2 in either layout).
    marker_id = (iy * nx + ix) // 2
    ids = marker_id[in_marker]
    black[in_marker] = ~cells[ids, cy[in_marker], cx[in_marker]]
    return black, on_board


class BoardRenderer:
    """Renders a board through one camera; the camera's rays are computed once and reused for every frame."""

    def __init__(self, camera: CameraModel, supersample: int = 2) -> None:
        if supersample < 1:
            raise ValueError("supersample must be >= 1")
        self.camera = camera
        self.supersample = int(supersample)
        s = self.supersample
        w, h = camera.width, camera.height
        # Sample positions inside each pixel; pixel centres are at integer coordinates (OpenCV's convention).
        offsets = (np.arange(s) + 0.5) / s - 0.5
        us = (np.arange(w)[:, None] + offsets[None, :]).ravel()
        vs = (np.arange(h)[:, None] + offsets[None, :]).ravel()
        uu, vv = np.meshgrid(us, vs)
        pixels = np.stack([uu.ravel(), vv.ravel()], 1)
        # float32 is plenty here (3e-6 relative) and halves the memory of large, supersampled images.
        self._rays = camera.unproject(pixels).astype(np.float32).reshape(h * s, w * s, 3)
        if camera.fov is not None:
            fov = camera.fov
            self._in_fov = ((uu - fov.cx) ** 2 + (vv - fov.cy) ** 2 <= fov.radius**2).reshape(h * s, w * s)
        else:
            self._in_fov = None

    def render(self, board: BoardSpec | CharucoSpec, T_camera_board: np.ndarray, *, blur_sigma_px: float = 0.0,
               noise_std: float = 0.0, rng: np.random.Generator | None = None, gain: float = 1.0,
               background: int = 40) -> np.ndarray:
        """BGR uint8 (H, W, 3) image of ``board`` (a checkerboard or a ChArUco board) at ``T_camera_board`` (mm).

        ``gain`` scales the board's brightness (illumination), ``background`` is the grey level where rays miss the
        board, ``blur_sigma_px`` a Gaussian blur (pixels) and ``noise_std`` additive Gaussian noise (grey levels).
        """
        import cv2

        T_camera_board = np.asarray(T_camera_board, dtype=np.float64)
        R_camera_board = T_camera_board[:3, :3]
        t_camera_board = T_camera_board[:3, 3]
        normal_camera = R_camera_board[:, 2]
        # Ray-plane intersection: the point s*d on the ray with normal . (s*d - t) = 0.
        denom = self._rays @ normal_camera.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(normal_camera @ t_camera_board) / denom
        hit = np.isfinite(depth) & (depth > 0)
        depth = np.where(hit, depth, 0).astype(np.float32)
        # Board-frame coordinates of the hit point: R^T (s*d - t).
        R_board_camera = R_camera_board.T.astype(np.float32)
        origin_board = (-R_camera_board.T @ t_camera_board).astype(np.float32)
        x_board = depth * (self._rays @ R_board_camera[0]) + origin_board[0]
        y_board = depth * (self._rays @ R_board_camera[1]) + origin_board[1]
        pattern = charuco_pattern if isinstance(board, CharucoSpec) else checkerboard_pattern
        black, on_board = pattern(board, x_board, y_board)
        level = np.where(black, BLACK_LEVEL * gain, WHITE_LEVEL * gain).astype(np.float32)
        level = np.where(hit & on_board, level, np.float32(background))
        if self._in_fov is not None:
            level = np.where(self._in_fov, level, np.float32(0))
        s = self.supersample
        h, w = self.camera.height, self.camera.width
        image = level.reshape(h, s, w, s).mean(axis=(1, 3))
        if blur_sigma_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
        if noise_std > 0:
            rng = rng if rng is not None else np.random.default_rng()
            image = image + rng.normal(0.0, noise_std, image.shape)
        gray = np.clip(np.rint(image), 0, 255).astype(np.uint8)
        return np.repeat(gray[:, :, None], 3, axis=2)


def render_checkerboard(camera: CameraModel, board: BoardSpec, T_camera_board: np.ndarray, *, supersample: int = 2,
                        blur_sigma_px: float = 0.0, noise_std: float = 0.0, rng: np.random.Generator | None = None,
                        gain: float = 1.0, background: int = 40) -> np.ndarray:
    """One BGR uint8 image of ``board`` at ``T_camera_board`` through ``camera`` (see ``BoardRenderer.render``).

    For many frames through the same camera build one ``BoardRenderer`` instead, which unprojects the rays once.
    """
    return BoardRenderer(camera, supersample).render(board, T_camera_board, blur_sigma_px=blur_sigma_px,
                                                     noise_std=noise_std, rng=rng, gain=gain, background=background)

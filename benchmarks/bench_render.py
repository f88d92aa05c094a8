"""Frames per second of the simulator's pure-NumPy renderers (endoscope scene and checkerboard).

Run: ``python benchmarks/bench_render.py [--frames 20]``. Prints one row per renderer and image size; the
endoscope renderer is timed along a sinus-endoscopy motion in a nasal cavity (sphere tracing, shading, noise), the
checkerboard renderer with 2x2 supersampling as the calibration video uses it. Scene voxelisation is timed once.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from endocal import geometry
from endocal.camera import CameraModel, FovCircle
from endocal.checkerboard import BoardSpec
from endocal.sim.board_render import BoardRenderer
from endocal.sim.calibration import board_distance_range
from endocal.sim.motion import board_motion, sinus_motion
from endocal.sim.nasal import build_nasal_scene
from endocal.sim.presets import make_camera
from endocal.sim.render import EndoscopeRenderer
from endocal.sim.scene import make_textures


def _camera(width: int, height: int) -> CameraModel:
    square = make_camera("pinhole", min(width, height))
    K = square.K.copy()
    K[0, 2], K[1, 2] = (width - 1) / 2, (height - 1) / 2
    return CameraModel("pinhole", width, height, K, square.dist, FovCircle(K[0, 2], K[1, 2], 0.47 * min(width, height)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    textures = make_textures(rng)
    t_textures = time.perf_counter() - start
    start = time.perf_counter()
    scene = build_nasal_scene(rng, textures=textures)
    t_scene = time.perf_counter() - start
    print(f"texture bank {t_textures:.2f} s, scene voxelisation {t_scene:.2f} s {scene.field.shape}")
    motion = sinus_motion(rng, scene, 4.0)
    board = BoardSpec(9, 6, 2.5)
    print(f"{'renderer':<12} {'size':>9} {'ms/frame':>9} {'frames/s':>9}")
    for width, height in ((160, 160), (256, 256), (320, 320), (640, 480)):
        camera = _camera(width, height)
        renderer = EndoscopeRenderer(camera)
        poses = motion.pose(np.linspace(0, 4.0, args.frames))
        renderer.render(scene, poses[0], rng)
        start = time.perf_counter()
        for T in poses:
            renderer.render(scene, T, rng)
        per_frame = (time.perf_counter() - start) / len(poses)
        print(f"{'endoscope':<12} {f'{width}x{height}':>9} {1000 * per_frame:9.1f} {1 / per_frame:9.1f}")
        extent = np.array([(board.cols - 1) * board.square_mm, (board.rows - 1) * board.square_mm])
        wiggle = board_motion(rng, 4.0, np.array([*extent / 2, 0.0]), extent, board_distance_range(camera, board))
        board_renderer = BoardRenderer(camera, 2)
        start = time.perf_counter()
        for T in wiggle.pose(np.linspace(0, 4.0, args.frames)):
            board_renderer.render(board, geometry.invert(T), noise_std=2.0, rng=rng)
        per_frame = (time.perf_counter() - start) / args.frames
        print(f"{'checkerboard':<12} {f'{width}x{height}':>9} {1000 * per_frame:9.1f} {1 / per_frame:9.1f}")


if __name__ == "__main__":
    main()

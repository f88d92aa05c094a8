"""A small rendered dataset for the evaluation tests: perspective views of a textured height field, exact truth.

The surface is ``z = depth + h(x, y)`` in the world frame (mm). A pinhole camera (OpenCV axes, z forward = world +z)
flies along +x at a few mm height with gentle rotations; each pixel's ray is intersected with the surface by
fixed-point iteration on the ray parameter. Colour = base + richness(x) * band-limited detail, with richness near 0
on one stretch of x (a low-texture region). A time-varying gain changes the illumination.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from endocal.artifacts import header, sha256_file, write_json
from endocal.camera import CameraModel
from endocal.dataset.contract import window_starts
from endocal.dataset.shard import SequenceData, write_shard
from endocal.geometry import anchor, from_rt, matrix_to_pose6d, rotvec_to_matrix, steps_from_poses
from endocal.scores import brightness_score, texture_score

GRID_MM = 0.05  # world sampling of the texture and height maps


class Surface:
    """A height field with a colour texture over x in [-10, 90] mm, y in [-30, 30] mm."""

    def __init__(self, rng: np.random.Generator, low_texture_x: tuple[float, float] = (38.0, 58.0)) -> None:
        self.x0, self.y0 = -10.0, -30.0
        nx, ny = int(100 / GRID_MM), int(60 / GRID_MM)
        self.height = gaussian_filter(rng.standard_normal((ny, nx)), 60) * 60.0
        detail = sum(gaussian_filter(rng.standard_normal((ny, nx, 3)), (s, s, 0)) * s for s in (1.5, 4.0, 10.0))
        detail = detail / detail.std()
        x = self.x0 + np.arange(nx) * GRID_MM
        a, b = low_texture_x
        richness = np.clip(np.minimum(np.abs(x - a), np.abs(x - b)) / 3.0, 0, 1)
        richness = np.where((x > a) & (x < b), 0.03, richness)
        self.colour = np.clip(120 + 55 * detail * richness[None, :, None], 0, 255).astype(np.float32)

    def _sample(self, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        coords = np.stack([(y - self.y0) / GRID_MM, (x - self.x0) / GRID_MM])
        return map_coordinates(grid, coords, order=1, mode="nearest")

    def render(self, K: np.ndarray, T_world_camera: np.ndarray, size: int, depth: float, gain: float) -> np.ndarray:
        """RGB uint8 (size, size, 3) image of the surface seen from ``T_world_camera``."""
        v, u = np.mgrid[0:size, 0:size].astype(np.float64)
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        d = rays @ T_world_camera[:3, :3].T
        c = T_world_camera[:3, 3]
        s = (depth - c[2]) / d[:, 2]
        for _ in range(8):
            p = c + s[:, None] * d
            s = (depth + self._sample(self.height, p[:, 0], p[:, 1]) - c[2]) / d[:, 2]
        p = c + s[:, None] * d
        rgb = np.stack([self._sample(self.colour[..., ch], p[:, 0], p[:, 1]) for ch in range(3)], -1)
        return np.clip(rgb * gain, 0, 255).reshape(size, size, 3).astype(np.uint8)


def camera_path(rng: np.random.Generator, n: int, x_start: float, x_end: float) -> np.ndarray:
    """``T_world_camera`` (n, 4, 4): along +x at ~6 mm height with smooth small rotations."""
    t = np.linspace(0, 1, n)
    x = x_start + (x_end - x_start) * t
    y = 3.0 * np.sin(2 * np.pi * t + rng.uniform(0, 6))
    z = -6.0 + 0.8 * np.sin(4 * np.pi * t + rng.uniform(0, 6))
    phase = rng.uniform(0, 6, 3)
    rotvec = 0.08 * np.stack([np.sin(2 * np.pi * t + phase[0]), np.sin(3 * np.pi * t + phase[1]),
                              np.sin(np.pi * t + phase[2])], -1)
    return from_rt(rotvec_to_matrix(rotvec), np.stack([x, y, z], -1))


def make_eval_dataset(root: str | Path, frames: int = 60, size: int = 128, horizon: int = 8, seed: int = 0,
                      test_sequences: int = 2, gap: bool = True) -> Path:
    """Write a dataset (1 train, 1 val, ``test_sequences`` test sequences) under ``root``; returns ``root``.

    Test sequence 0 crosses the low-texture stretch; a 3-frame tracking dropout sits in the middle of each
    sequence when ``gap``. Known pinhole camera (no distortion, FOV circle inside the image), so the undistorted
    K of ``endocal.camera.undistort_maps`` equals K.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    surface = Surface(rng)
    f = 0.5 * size / np.tan(np.deg2rad(35))
    c = (size - 1) / 2.0
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    camera = CameraModel("pinhole", size, size, K, np.zeros(5))
    yy, xx = np.mgrid[:size, :size]
    mask = np.hypot(yy - c, xx - c) <= size / 2
    layout = [("S01", "S01_L_pre", "train", (0.0, 30.0)), ("S02", "S02_L_pre", "val", (60.0, 85.0))]
    layout += [(f"S{3 + i:02d}", f"S{3 + i:02d}_L_pre", "test", span)
               for i, span in enumerate([(26.0, 70.0), (0.0, 30.0), (60.0, 85.0)][:test_sequences])]
    shards, splits, train_actions, train_states = [], {"train": [], "val": [], "test": []}, [], []
    for specimen, sequence, split, (xa, xb) in layout:
        T_world_camera = camera_path(rng, frames, xa, xb)
        gain = 1.0 + 0.25 * np.sin(np.linspace(0, 3 * np.pi, frames) + rng.uniform(0, 6))
        gain[frames // 3:] *= 0.8
        images = np.stack([surface.render(K, T, size, 0.0, g) for T, g in zip(T_world_camera, gain, strict=True)])
        images[:, ~mask] = 0
        valid = np.ones(frames, bool)
        if gap:
            valid[frames // 2: frames // 2 + 3] = False
        pose = anchor(T_world_camera, 0)
        pose[~valid] = np.nan
        bgr = images[..., ::-1]
        seq = SequenceData(images=images, mask=mask, time=100.0 + np.arange(frames) / 30.0, pose=pose, valid=valid,
                           texture=np.array([texture_score(im, mask) for im in bgr], np.float32),
                           brightness=np.array([brightness_score(im, mask) for im in bgr], np.float32),
                           attrs={"specimen": specimen, "sequence": sequence, "fps": 30.0})
        rel = f"shards/{specimen}/{sequence}.h5"
        write_shard(root / rel, seq)
        shards.append({"path": rel, "sequence": sequence, "specimen": specimen, "split": split, "frames": frames,
                       "sha256": sha256_file(root / rel)})
        splits[split].append(sequence)
        if split == "train":
            steps = matrix_to_pose6d(steps_from_poses(anchor(T_world_camera, 0)))
            t0 = window_starts(valid, horizon)
            train_actions.append(steps[t0[:, None] + np.arange(horizon)].reshape(-1, 6))
            train_states.append(matrix_to_pose6d(pose[t0]))

    def stats(x: np.ndarray) -> dict:
        return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
                "std": x.std(0).tolist(), "count": len(x)}

    manifest = header("endo.dataset", 1, config={"synthetic": "tests/data/eval_synth", "seed": seed})
    manifest.update({"splits": splits, "horizon": horizon, "size": size,
                     "stats": {"state": stats(np.concatenate(train_states)),
                               "action": stats(np.concatenate(train_actions))},
                     "shards": shards, "camera": camera.to_dict()})
    write_json(root / "manifest.json", manifest)
    return root

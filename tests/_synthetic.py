"""A small synthetic dataset in the on-disk layout of docs/design.md ("Dataset on disk"), for the training tests.

Each camera looks straight down at a periodic random texture (orthographic view); its in-plane translation and roll
move the image exactly as the pose does, so the image pair reveals the in-plane motion. The motion along the optical
axis is invisible in the images but is a function of the state (``dz = 0.5 tanh(x / 5)`` mm per frame, x the
anchored lateral position), so a policy needs both inputs to predict the full step actions.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endocal.artifacts import header, sha256_file, write_json
from endocal.dataset.contract import window_starts
from endocal.dataset.shard import SequenceData, write_shard
from endocal.dataset.stats import dataset_stats
from endocal.geometry import from_rt, rotvec_to_matrix

PX_PER_MM = 2.0  # image scale at the dataset size of 64 px


def _texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Periodic band-limited colour noise (filtered in Fourier space, so it tiles with BORDER_WRAP)."""
    f = np.fft.fftfreq(size)
    radius = np.hypot(f[:, None], f[None, :])
    filt = np.exp(-(radius / 0.06) ** 2)
    chans = [np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * filt)) for _ in range(3)]
    tex = np.stack(chans, -1)
    tex = (tex - tex.mean()) / tex.std()
    return np.clip(128 + 50 * tex, 0, 255).astype(np.uint8)


def _trajectory(rng: np.random.Generator, n: int) -> np.ndarray:
    """Anchored poses (n, 4, 4): smooth random in-plane velocity and roll, state-driven depth motion."""
    T = [np.eye(4)]
    v = rng.normal(0, 0.5, 2)
    roll_rate = 0.0
    for _ in range(n - 1):
        x = T[-1][0, 3]
        v = 0.85 * v + rng.normal(0, 0.25, 2) - 0.01 * np.array([x, T[-1][1, 3]])
        roll_rate = 0.9 * roll_rate + rng.normal(0, 0.004)
        dz = 0.5 * np.tanh(x / 5.0)
        step = from_rt(rotvec_to_matrix(np.array([0.0, 0.0, roll_rate])), np.array([v[0], v[1], dz]))
        T.append(T[-1] @ step)
    return np.stack(T)


def _render(texture: np.ndarray, T_anchor_camera: np.ndarray, offset: np.ndarray, size: int) -> np.ndarray:
    """Orthographic view of the texture plane: pixel u maps to plane point t_xy + R_xy (u - c) / PX_PER_MM."""
    R = T_anchor_camera[:2, :2]
    c = (size - 1) / 2
    M = np.zeros((2, 3))
    M[:, :2] = R
    M[:, 2] = PX_PER_MM * T_anchor_camera[:2, 3] - R @ np.array([c, c]) + offset
    return cv2.warpAffine(texture, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_WRAP)


def make_dataset(root: str | Path, frames: dict[str, int] | None = None, horizon: int = 8, size: int = 64,
                 seed: int = 0, gap: bool = True, sequences: dict[str, int] | None = None) -> Path:
    """Write shards and manifest.json under ``root``; splits by specimen; stats over train windows only.

    ``frames`` maps split -> frames per sequence, ``sequences`` split -> number of sequences (default 2 train, 1 val,
    1 test), each on its own specimen with its own texture.
    """
    root = Path(root)
    frames = frames or {"train": 200, "val": 120, "test": 120}
    counts = sequences or {"train": 2, "val": 1, "test": 1}
    rng = np.random.default_rng(seed)
    layout = []
    for split in ("train", "val", "test"):
        for _ in range(counts[split]):
            specimen = f"S{len(layout) + 1:02d}"
            layout.append((specimen, f"{specimen}_L_pre", split))
    shards, splits = [], {"train": [], "val": [], "test": []}
    train = []
    for specimen, sequence, split in layout:
        n = frames[split]
        T = _trajectory(rng, n)
        texture = _texture(rng)
        offset = rng.uniform(0, 256, 2)
        images = np.stack([_render(texture, T[i], offset, size) for i in range(n)])
        valid = np.ones(n, bool)
        if gap and n >= 30:
            valid[n // 2: n // 2 + 3] = False  # a tracking dropout: no window may cross it
        pose = T.copy()
        pose[~valid] = np.nan
        yy, xx = np.mgrid[:size, :size]
        seq = SequenceData(
            images=images, mask=np.hypot(yy - (size - 1) / 2, xx - (size - 1) / 2) <= size / 2,
            time=np.arange(n) / 30.0, pose=pose, valid=valid,
            texture=images.std(axis=(1, 2, 3)).astype(np.float32),
            brightness=images.mean(axis=(1, 2, 3)).astype(np.float32),
            attrs={"specimen": specimen, "sequence": sequence, "side": "left", "phase": "pre", "fps": 30.0},
        )
        rel = f"shards/{specimen}/{sequence}.h5"
        write_shard(root / rel, seq)
        shards.append({"path": rel, "sequence": sequence, "specimen": specimen, "split": split, "frames": n,
                       "windows": len(window_starts(valid, horizon)), "sha256": sha256_file(root / rel)})
        splits[split].append(sequence)
        if split == "train":
            train.append((pose, seq.pose6d, valid))

    manifest = header("endo.dataset", 1, config={"synthetic": True, "seed": seed})
    # validate wants the camera and hand-eye blocks a builder records; the orthographic renderer has no lens, so
    # these are placeholders. Stats as the builder computes them (from the stored float32 pose6d).
    manifest.update({"splits": splits, "horizon": horizon, "size": size, "stats": dataset_stats(train, horizon),
                     "shards": shards,
                     "camera": {"model": "pinhole", "image_size": [size, size],
                                "K": [[PX_PER_MM, 0, (size - 1) / 2], [0, PX_PER_MM, (size - 1) / 2], [0, 0, 1]],
                                "dist": [0.0] * 5, "fov_circle": None},
                     "handeye": {"T_marker_camera": np.eye(4).tolist(), "time_offset_s": 0.0}})
    write_json(root / "manifest.json", manifest)
    return root

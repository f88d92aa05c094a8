"""Training windows over dataset shards, the normaliser saved with every model, and the SE(3) state noise.

A window at ``t`` (docs/artifacts.md, "dataset/"): frames ``t..t+k`` all valid; inputs ``I_t``, ``I_{t+k}`` and the
state ``pose6d[t]``; targets the k step actions ``6D(inv(pose[i-1]) @ pose[i])``, ``i = t+1..t+k``. Images stay uint8
until the batch is on the device. Each DataLoader worker opens its own h5py handles on first use (an HDF5 handle must
not cross a fork).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from endocal.dataset.contract import load_manifest, window_starts, window_targets
from endocal.dataset.shard import ShardImages, read_shard
from endocal.errors import EndoError
from endocal.geometry import invert, matrix_to_pose6d, pose6d_to_matrix, poses_from_steps
from endotrain.model.flow import chained_flow, compose_flows, estimators, scaled_flow, step_flows


def resize_images(images: np.ndarray, size: int) -> np.ndarray:
    """Resize uint8 images (..., S, S, 3) to (..., size, size, 3) with area averaging (no-op at the same size)."""
    if images.shape[-2] == size:
        return images
    import cv2

    flat = images.reshape((-1,) + images.shape[-3:])
    out = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in flat])
    return out.reshape(images.shape[:-3] + (size, size, 3))


def _resized_images(shard: Path, size: int) -> np.ndarray:
    """A shard's images resized to ``size``, read a block at a time (the whole shard at its own size, 1.3 GB for
    10 minutes at 160 px, is never in memory beside the result)."""
    images = ShardImages(shard)
    out = np.empty((len(images), size, size, 3), np.uint8)
    for start in range(0, len(images), ShardImages.BLOCK):
        out[start:start + ShardImages.BLOCK] = resize_images(images[start:start + ShardImages.BLOCK], size)
    images.close()
    return out


def available_memory_bytes() -> int | None:
    """The memory the system can give without swapping (Linux ``MemAvailable``), or None where it is not known."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_cache_memory(split: str, frames: int, size: int, flow_maps: int) -> None:
    """Refuse, before any work, an image cache (``[train] cache_images``) the machine's free memory cannot hold:
    ``frames`` images at ``size`` px and, with the chained flow, ``flow_maps`` float32 flow fields per frame."""
    needed = frames * size * size * (3 + 8 * flow_maps)
    available = available_memory_bytes()
    if available is not None and needed > 0.9 * available:
        raise EndoError(f"the {split} split's image cache needs {needed / 2**30:.1f} GiB ({frames} frames at {size} px"
                        f"{' with their flows' if flow_maps else ''}), more than the {available / 2**30:.1f} GiB of "
                        "free memory; set cache_images = false under [train] in a --config file (frames are then "
                        "read from the shards at each step, slower), or train on fewer sequences")


def images_to_tensor(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, S, S, 3) RGB on the device -> float (B, 3, S, S) in [-1, 1]."""
    return images.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)


@dataclass(frozen=True)
class TrainingNoise:
    """Per-sample randomness of a training window, drawn from ``rng([seed, epoch, index])``.

    Deriving it from the window index (not from a stream) makes a sample's noise independent of batch composition,
    DataLoader workers and the number of DDP processes, and makes a resumed epoch identical to an uninterrupted one.
    """

    rot_sigma_rad: float  # zero-mean Gaussian rotation-vector perturbation of the state, per axis
    trans_sigma_mm: float  # zero-mean Gaussian translation perturbation of the state, per axis
    train_steps: int  # diffusion timesteps are drawn uniformly from 0..train_steps-1
    seed: int
    quarter_turns: bool = False  # rotate each window by a random multiple of 90 deg about the optical axis
    reverse: bool = False  # play half of the windows backwards
    mirror: bool = False  # reflect half of the windows left to right
    brightness_jitter: float = 0.0  # std of the log of a gain applied to both frames of a window
    colour_jitter: float = 0.0  # std of the log of a per-channel gain applied to both frames of a window


MIRROR = np.diag([-1.0, 1.0, 1.0])  # camera-frame map of a left-right image flip


def _roll(turns: int) -> np.ndarray:
    """``Q^turns`` with ``Q = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]``: the camera-frame map of one ``np.rot90``."""
    return np.linalg.matrix_power(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), turns)


def conjugate6d(pose6d: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """6D poses or steps (..., 6) of the trajectory whose every camera frame (the anchor's too) is mapped by the
    orthogonal ``Q``: each pose becomes ``Q T Q^-1``. A rotation vector maps as an axial vector, ``det(Q) Q r``, a
    translation as ``Q t``; ``Q.T`` maps back."""
    axial = np.linalg.det(Q) * Q
    return np.concatenate([pose6d[..., :3] @ axial.T, pose6d[..., 3:] @ Q.T], axis=-1)


def quarter_turn(img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, action6d: np.ndarray,
                 turns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The same window recorded by the camera rolled ``turns`` x 90 deg about its optical axis (an exact
    augmentation).

    ``np.rot90`` moves the pixel (u, v) (centred) to (v, -u), i.e. camera coordinates ``p' = Q p`` with
    ``Q = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]``. The whole sequence is taken as rolled, its first frame too, so the
    anchored state becomes ``Q T inv(Q)`` (the first frame's state stays the identity) and every step action
    ``Q dT inv(Q)``. Exact for a principal point at the image centre with square pixels, as the dataset's
    undistorted images are (docs/artifacts.md, "dataset/").
    """
    return WindowMap(turns, False).window(img_t, img_tk, state6d, action6d)


def turn_flow(flow: np.ndarray, turns: int) -> np.ndarray:
    """The flow channels (..., 2, S, S) of the window that ``quarter_turn`` rolls: the field turned like the images
    and each vector ``(du, dv)`` mapped as the pixels are, to ``(dv, -du)`` per turn."""
    Q = _roll(turns)[:2, :2]
    return np.einsum("ij,...jhw->...ihw", Q, np.rot90(flow, turns, axes=(-2, -1))).astype(flow.dtype)


def mirror_window(img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray,
                  action6d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The window seen in a mirror (an exact augmentation): images flipped left to right, i.e. camera coordinates
    ``p' = M p`` with ``M = diag(-1, 1, 1)``, and the trajectory reflected with them (``M T M``; a rotation vector
    becomes ``(r_x, -r_y, -r_z)``, a translation ``(-t_x, t_y, t_z)``). The sinus of one side becomes the other
    side's; exact for a principal point at the image centre, as the dataset's undistorted images are.
    """
    return WindowMap(0, True).window(img_t, img_tk, state6d, action6d)


def mirror_flow(flow: np.ndarray) -> np.ndarray:
    """The flow channels (..., 2, S, S) of the window that ``mirror_window`` reflects: flipped left to right,
    ``du`` negated."""
    out = flow[..., ::-1].copy()
    out[..., 0, :, :] *= -1
    return out


@dataclass(frozen=True)
class WindowMap:
    """One exact map of a window: a roll by ``turns`` x 90 deg about the optical axis (``quarter_turn``), then the
    mirror when ``mirror`` (``mirror_window``), applied to batches; ``unmap`` takes predicted steps back."""

    turns: int
    mirror: bool

    @property
    def Q(self) -> np.ndarray:
        """The camera-frame map ``p' = Q p``."""
        return MIRROR @ _roll(self.turns) if self.mirror else _roll(self.turns)

    def images(self, images: np.ndarray) -> np.ndarray:
        """Mapped images (..., S, S, 3)."""
        out = np.rot90(images, self.turns, axes=(-3, -2))
        return np.ascontiguousarray(out[..., ::-1, :] if self.mirror else out)

    def flow(self, flow: np.ndarray) -> np.ndarray:
        """Mapped flow channels (..., 2, S, S)."""
        out = turn_flow(flow, self.turns)
        return np.ascontiguousarray(mirror_flow(out) if self.mirror else out)

    def poses(self, pose6d: np.ndarray) -> np.ndarray:
        """Mapped states or steps (..., 6)."""
        return conjugate6d(pose6d, self.Q)

    def window(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray,
               action6d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A whole window mapped: its two images, its state and its steps (in their own dtype)."""
        return (self.images(img_t), self.images(img_tk), self.poses(state6d),
                self.poses(action6d).astype(action6d.dtype))

    def unmap(self, pose6d: np.ndarray) -> np.ndarray:
        """States or steps (..., 6) of the mapped window taken back to the original camera."""
        return conjugate6d(pose6d, self.Q.T)


def window_maps(quarter_turns: bool, mirror: bool) -> tuple[WindowMap, ...]:
    """The group of maps that training with ``quarter_turns`` and ``mirror`` draws from (the identity first)."""
    return tuple(WindowMap(turns, flip) for flip in ((False, True) if mirror else (False,))
                 for turns in (range(4) if quarter_turns else (0,)))


def reverse_window(img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray,
                   action6d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The window played backwards (an exact augmentation): images swapped, the state ``T_{t+k}`` and the steps
    ``inv(dT_{t+k}), ..., inv(dT_{t+1})``. The same pair of views then comes with opposite motions, so the policy
    cannot answer from the appearance of a training scene alone and must read the motion between the images.
    """
    steps = pose6d_to_matrix(action6d.astype(np.float64))
    state = matrix_to_pose6d(poses_from_steps(pose6d_to_matrix(state6d), steps)[-1])
    action = matrix_to_pose6d(invert(steps[::-1])).astype(action6d.dtype)
    return img_tk, img_t, state, action


def jitter_gains(rng: np.random.Generator, brightness: float, colour: float) -> np.ndarray:
    """Per-channel RGB gains (3,) of one window: a common log-normal gain of log-std ``brightness`` times
    per-channel ones of log-std ``colour`` (a scope's exposure and white balance differ between recordings)."""
    return np.exp(brightness * rng.standard_normal() + colour * rng.standard_normal(3))


def apply_gains(image: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """uint8 RGB image (..., 3) times per-channel ``gains``, rounded and clipped to uint8."""
    return np.clip(np.rint(image * gains.astype(np.float32)), 0, 255).astype(np.uint8)


def state_noise(rng: np.random.Generator, rot_sigma_rad: float, trans_sigma_mm: float) -> np.ndarray:
    """One draw of the zero-mean Gaussian SE(3) state noise as a 6D pose ``[dr, dt]``: ``dr ~ N(0, sr^2 I)``,
    ``dt ~ N(0, st^2 I)``."""
    return np.concatenate([rng.normal(0.0, rot_sigma_rad, 3), rng.normal(0.0, trans_sigma_mm, 3)])


def perturb_state(state6d: np.ndarray, noise6d: np.ndarray) -> np.ndarray:
    """The pose ``T @ [R(dr), dt]`` for the state ``T`` and a draw of ``state_noise``: the perturbation is applied
    in the camera frame (right-multiplied), the same frame as the step actions."""
    return matrix_to_pose6d(pose6d_to_matrix(state6d) @ pose6d_to_matrix(noise6d))


class WindowDataset(torch.utils.data.Dataset):
    """All valid windows of one split. Items are dicts of tensors: ``img_t``, ``img_tk`` uint8 (S, S, 3),
    ``state`` (6,) float32, ``action`` (k, 6) float32, ``index``; with ``noise`` also ``t`` (int64) and ``eps``
    (k, 6) float32 and a perturbed ``state``; with ``chained_flow`` also ``flow`` (2, S, S) float32, the flow from
    ``I_t`` to ``I_{t+k}`` chained through the frames between (``endotrain.model.flow.chained_flow``, scaled).
    """

    def __init__(self, root: str | os.PathLike, split: str, horizon: int, image_size: int, stride: int = 1,
                 cache: bool = False, noise: TrainingNoise | None = None, chained_flow: bool = False,
                 flow_estimator: str = "farneback") -> None:
        self.root = Path(root)
        self.chained_flow = chained_flow
        self.flow_estimator = flow_estimator
        manifest = load_manifest(self.root)
        if split not in manifest["splits"]:
            raise EndoError(f"{self.root}/manifest.json has no {split!r} split")
        self.horizon = horizon
        self.image_size = image_size
        self.noise = noise
        self.epoch = 0
        wanted = set(manifest["splits"][split])
        self.shard_paths: list[Path] = []
        self.sequences: list[str] = []
        seq_index, starts, states, actions = [], [], [], []
        for entry in manifest["shards"]:
            if entry["sequence"] not in wanted:
                continue
            seq = read_shard(self.root / entry["path"], images=False)
            t0 = window_starts(seq.valid, horizon, stride)
            if len(t0) == 0:
                continue
            self.shard_paths.append(self.root / entry["path"])
            self.sequences.append(entry["sequence"])
            seq_index.append(np.full(len(t0), len(self.shard_paths) - 1))
            starts.append(t0)
            states.append(matrix_to_pose6d(seq.pose[t0]))
            actions.append(window_targets(seq.pose, t0, horizon))
        if not starts:
            raise EndoError(f"split {split!r} of {self.root} has no window of {horizon + 1} valid frames; "
                            "check the dataset's valid flags or use a shorter horizon")
        self.seq_index = np.concatenate(seq_index)
        self.starts = np.concatenate(starts)
        self.states = np.concatenate(states)  # float64: the noise is composed in float64, cast on output
        self.actions = np.concatenate(actions).astype(np.float32)
        self._files: dict[int, Any] = {}
        self._pid = -1
        self._cache: list[np.ndarray] | None = None
        self._steps: list[list[np.ndarray]] | None = None  # per sequence, per estimator
        if cache:
            frames = sum(int(entry["frames"]) for entry in manifest["shards"] if entry["sequence"] in self.sequences)
            check_cache_memory(split, frames, image_size, len(estimators(flow_estimator)) if chained_flow else 0)
            self._cache = [_resized_images(p, image_size) for p in self.shard_paths]
            if chained_flow:  # every window's chained flow composes these neighbour flows
                self._steps = [[step_flows(images, name) for name in estimators(flow_estimator)]
                               for images in self._cache]

    def __len__(self) -> int:
        return len(self.starts)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose per-sample noise is drawn (call before creating the epoch's iterator)."""
        self.epoch = epoch

    def _images(self, seq: int) -> Any:
        """The sequence's images: the resized cache, or the shard's HDF5 dataset opened in this process."""
        if self._cache is not None:
            return self._cache[seq]
        if self._pid != os.getpid():  # first use in this process (main or a freshly forked worker)
            import h5py

            self._files = {}
            self._pid = os.getpid()
            self._h5py = h5py
        if seq not in self._files:
            self._files[seq] = self._h5py.File(self.shard_paths[seq], "r")
        return self._files[seq]["images"]

    def _frames(self, seq: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        images = self._images(seq)
        if self._cache is not None:
            return images[t], images[t + self.horizon]
        both = resize_images(np.stack([images[t], images[t + self.horizon]]), self.image_size)
        return both[0], both[1]

    def _flow(self, seq: int, t: int) -> np.ndarray:
        """The window's flow chained through its frames, as encoder channels (2, S, S)."""
        if self._steps is not None:
            flows = [compose_flows(steps[t:t + self.horizon]) for steps in self._steps[seq]]
            return scaled_flow(flows[0] if len(flows) == 1 else np.stack(flows))
        frames = self._images(seq)[t:t + self.horizon + 1]
        frames = frames if self._cache is not None else resize_images(frames, self.image_size)
        return scaled_flow(chained_flow(frames, self.flow_estimator))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        seq, t = int(self.seq_index[index]), int(self.starts[index])
        img_t, img_tk = self._frames(seq, t)
        state, action = self.states[index], self.actions[index]
        item = {"index": torch.tensor(index)}
        flow = self._flow(seq, t) if self.chained_flow else None
        if self.noise is not None:
            rng = np.random.default_rng([self.noise.seed, self.epoch, index])
            noise = state_noise(rng, self.noise.rot_sigma_rad, self.noise.trans_sigma_mm)
            item["t"] = torch.tensor(int(rng.integers(0, self.noise.train_steps)))
            item["eps"] = torch.from_numpy(rng.standard_normal((self.horizon, 6)).astype(np.float32))
            # drawn last, so that the other draws do not depend on these options
            turns = int(rng.integers(0, 4)) if self.noise.quarter_turns else 0
            reverse = self.noise.reverse and rng.random() < 0.5
            mirror = self.noise.mirror and rng.random() < 0.5
            if self.noise.brightness_jitter or self.noise.colour_jitter:
                # the chained flow stays the recorded frames': a gain scales both sides of Farneback's equations
                gains = jitter_gains(rng, self.noise.brightness_jitter, self.noise.colour_jitter)
                img_t, img_tk = apply_gains(img_t, gains), apply_gains(img_tk, gains)
            if reverse:  # before the noise, so that it perturbs the reversed window's own state, T_{t+k}
                img_t, img_tk, state, action = reverse_window(img_t, img_tk, state, action)
            state = perturb_state(state, noise)
            if turns:
                img_t, img_tk, state, action = quarter_turn(img_t, img_tk, state, action, turns)
                flow = None if flow is None else turn_flow(flow, turns)
            if mirror:
                img_t, img_tk, state, action = mirror_window(img_t, img_tk, state, action)
                flow = None if flow is None else mirror_flow(flow)
        if flow is not None:
            item["flow"] = torch.from_numpy(np.ascontiguousarray(flow))
        item["img_t"] = torch.from_numpy(np.ascontiguousarray(img_t))
        item["img_tk"] = torch.from_numpy(np.ascontiguousarray(img_tk))
        item["action"] = torch.from_numpy(np.ascontiguousarray(action))
        item["state"] = torch.from_numpy(np.asarray(state, dtype=np.float32))
        return item

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_files"], state["_pid"] = {}, -1  # h5py handles never cross a process boundary
        state.pop("_h5py", None)
        return state


def augmented_stats(stats: dict[str, dict[str, Any]], noise: TrainingNoise | None) -> dict[str, dict[str, Any]]:
    """The manifest's train statistics with each state and action ``[min, max]`` widened to the windows that
    ``noise``'s rolls, mirroring and reversal make (mean and std as they are).

    Rolls and the mirror map each rotation-vector and translation component to plus or minus another
    (``conjugate6d``), so the box of the augmented windows is the union of the mapped boxes. Without this the rolled
    windows of a scope that moves more sideways than up fall outside [-1, 1], where the sampler's x0 clipping
    cannot reach them.
    """
    if noise is None:
        return stats
    maps = [(1.0, m.Q) for m in window_maps(noise.quarter_turns, noise.mirror)]
    # A reversed window's state is its end pose, which may lie outside the starts' range (a sequence's last k frames
    # start no window); states are not clipped, so their range stays. Its steps are the inverted ones: the
    # rotation vector changes sign (a sign, not -Q, which an axial vector ignores), the translation t becomes
    # -R^T t, within |R^T t - t| <= angle * |t| of -t (the margin added below).
    maps_of = {"state": maps, "action": maps + [(-1.0, Q) for _, Q in maps] if noise.reverse else maps}
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T
    out = {key: dict(value) for key, value in stats.items()}
    for key in ("state", "action"):
        lo, hi = np.asarray(stats[key]["min"], np.float64), np.asarray(stats[key]["max"], np.float64)
        new_lo, new_hi = lo.copy(), hi.copy()
        for part in (slice(0, 3), slice(3, 6)):
            box = np.where(corners, hi[part], lo[part])  # the 8 corners of this part's box
            for sign, Q in maps_of[key]:
                mapped = sign * box @ ((np.linalg.det(Q) * Q) if part.start == 0 else Q).T  # axial vs polar vector
                new_lo[part] = np.minimum(new_lo[part], mapped.min(0))
                new_hi[part] = np.maximum(new_hi[part], mapped.max(0))
        if key == "action" and noise.reverse:
            margin = np.linalg.norm(np.maximum(-lo[:3], hi[:3])) * np.linalg.norm(np.maximum(-lo[3:], hi[3:]))
            new_lo[3:] -= margin
            new_hi[3:] += margin
        out[key] = {**stats[key], "min": new_lo.tolist(), "max": new_hi.tolist()}
    return out


class Normaliser:
    """Per-dimension normalisation of states and actions from the manifest's train-window statistics.

    ``minmax`` maps [min, max] to [-1, 1] (what x0 clipping assumes); ``zscore`` maps mean/std to 0/1. A dimension
    whose half-range (or std) is below 1e-6 is only centred. Saved inside every checkpoint as plain lists.
    """

    def __init__(self, stats: dict[str, dict[str, Any]], mode: str = "minmax") -> None:
        if mode not in ("minmax", "zscore"):
            raise EndoError(f"normalisation {mode!r} is unknown; use minmax or zscore")
        self.mode = mode
        if any(stats.get(key, {}).get(s) is None for key in ("state", "action") for s in ("min", "max", "mean", "std")):
            raise EndoError("the dataset's stats are empty (no training window); rebuild it with more valid frames")
        self.stats = {key: {s: [float(v) for v in stats[key][s]] for s in ("min", "max", "mean", "std")}
                      for key in ("state", "action")}
        for key in ("state", "action"):
            if any(len(v) != 6 for v in self.stats[key].values()):
                raise EndoError(f"dataset stats for {key!r} must have 6 values each; rebuild the dataset")

    def _affine(self, key: str, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.stats[key]
        if self.mode == "minmax":
            lo, hi = torch.tensor(s["min"], dtype=torch.float64), torch.tensor(s["max"], dtype=torch.float64)
            center, half = (hi + lo) / 2, (hi - lo) / 2
        else:
            center, half = torch.tensor(s["mean"], dtype=torch.float64), torch.tensor(s["std"], dtype=torch.float64)
        return center.to(like.device, like.dtype), half.to(like.device, like.dtype)

    def normalise(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Physical units (mm, rad) -> normalised, for ``key`` in ``state``, ``action`` (last axis of length 6)."""
        center, half = self._affine(key, x)
        return (x - center) / torch.where(half < 1e-6, torch.ones_like(half), half)

    def denormalise(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Normalised -> physical units; a dimension that is constant in training stays at that constant."""
        center, half = self._affine(key, x)
        return x * torch.where(half < 1e-6, torch.zeros_like(half), half) + center

    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "stats": self.stats}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Normaliser:
        return cls(data["stats"], data["mode"])

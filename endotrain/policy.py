"""The trained motion policy as a NumPy-in, NumPy-out predictor (the evaluation code's entry point).

``Policy.load(path).predict(img_t, img_tk, state6d)`` returns the k denormalised step actions ``dT_{t+1..t+k}`` in
6D ``[rotvec (rad), t (mm)]`` (docs/artifacts.md, "Checkpoints"); a policy that chains its flow through the window
(``needs_window_frames``) also takes ``frames``, every frame of each window.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from endocal.artifacts import Hashed
from endocal.validation import check_checkpoint, check_inference_steps, check_weights
from endotrain.config import Config, validate
from endotrain.data import Normaliser, WindowMap, images_to_tensor, resize_images, window_maps
from endotrain.diffusion import DDIM
from endotrain.model import MotionPolicyNet
from endotrain.model.flow import chained_flow, scaled_flow


class Policy:
    """A policy network with its normaliser and sampler, in evaluation mode on one device."""

    def __init__(self, model: MotionPolicyNet, normaliser: Normaliser, config: Config,
                 device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.normaliser = normaliser
        self.config = config
        self.ddim = DDIM(config.diffusion.train_steps, config.diffusion.spacing, config.diffusion.clip_sample)
        self.average_symmetries = bool(config.diffusion.average_symmetries)
        self.noise_draws = config.diffusion.noise_draws
        self.checkpoint: Hashed | None = None  # the file and the SHA-256 of the bytes ``load`` read

    @property
    def horizon(self) -> int:
        """k, the number of step actions per prediction."""
        return self.config.model.horizon

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> Policy:
        """Load ``best.pt`` / ``last.pt`` written by ``endo train`` (``torch.load(weights_only=True)``)."""
        from endotrain.checkpoint import read_checkpoint

        ckpt, sha256 = read_checkpoint(path)
        check_checkpoint(ckpt, path)
        config = Config.from_dict(ckpt["config"])
        validate(config)
        with torch.device("meta"):  # names and shapes only: a config of another size allocates nothing
            model = MotionPolicyNet(config.model)
        check_weights(model.state_dict(), ckpt["model"], path)
        model.load_state_dict(ckpt["model"], assign=True)  # the checkpoint's tensors become the weights
        policy = cls(model, Normaliser.from_dict(ckpt["normaliser"]), config, device)
        policy.checkpoint = Hashed(path, sha256)
        return policy

    @property
    def needs_window_frames(self) -> bool:
        """True when ``predict`` needs every frame of each window (``[model] chained_flow``), not only two."""
        return bool(self.config.model.chained_flow)

    @torch.no_grad()
    def sample_normalised(self, img_t: torch.Tensor, img_tk: torch.Tensor, state: torch.Tensor, steps: int,
                          seed: int, flow: torch.Tensor | None = None, draws: int = 1) -> torch.Tensor:
        """DDIM sample of normalised actions (B, k, 6) from uint8 images (B, S, S, 3) at the model size and
        normalised states (B, 6), all on the device; ``flow`` (B, 2, S, S) the chained flow where the model reads it.

        Every window starts from the same noises ``randn(draws, k, 6)`` of ``seed``, so a window's prediction
        depends only on its own inputs and the seed, never on the other windows in its batch. With ``draws`` > 1
        the images are encoded once and the draws' x0s are averaged (``[diffusion] noise_draws``).
        """
        if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
            raise ValueError(f"draws {draws!r} must be a whole number, at least 1")
        cond = self.model.condition(images_to_tensor(img_t), images_to_tensor(img_tk), state, flow)
        generator = torch.Generator().manual_seed(seed)
        noise = torch.randn((draws, 1, self.horizon, 6), generator=generator).to(self.device)
        noise = noise.expand(-1, len(state), -1, -1).reshape(draws * len(state), self.horizon, 6)
        cond = cond.repeat(draws, *([1] * (cond.dim() - 1)))
        x0 = self.ddim.sample(lambda x, t: self.model.denoise(x, t, cond), noise.contiguous(), steps)
        return x0.reshape(draws, len(state), self.horizon, 6).mean(dim=0)

    @property
    def maps(self) -> tuple[WindowMap, ...]:
        """The maps ``predict`` averages over: the rolls and mirrors of training with ``average_symmetries``, else
        the identity alone."""
        train = self.config.train
        return window_maps(train.quarter_turns, train.mirror) if self.average_symmetries else window_maps(False, False)

    @torch.no_grad()
    def predict(self, img_t: np.ndarray, img_tk: np.ndarray, state6d: np.ndarray, steps: int | None = None,
                seed: int = 0, batch_size: int = 256, frames: np.ndarray | None = None) -> np.ndarray:
        """Step actions (B, k, 6) in mm/rad for uint8 RGB images (B, S, S, 3) at the dataset size and states (B, 6).

        Images are resized to the model's size as in training; ``steps`` DDIM steps (default: the configured
        ``[diffusion] inference_steps``); ``seed`` fixes the noise. A policy that ``needs_window_frames`` also takes
        ``frames`` (B, k + 1, S, S, 3), every frame of each window from ``I_t`` to ``I_{t+k}``.

        With ``average_symmetries`` each window is also predicted rolled and mirrored as in training (images, state
        and flow mapped exactly, ``endotrain.data.WindowMap``), each prediction is mapped back and the ``maps``'
        predictions are averaged, rotation vectors as vectors (their steps are a few degrees at most, where the
        mean of rotation vectors and the rotations' chordal mean differ by far less than the spread averaged
        out). The average is equivariant by construction: the rolled window gets the rolled prediction.
        With ``noise_draws`` > 1 each copy is sampled from that many noises and the samples are averaged.
        ``batch_size`` counts the mapped copies the image encoder sees (a pass takes at least one window with its
        copies); the denoiser, small beside it, runs ``noise_draws`` times as many rows.
        """
        img_t, img_tk = np.asarray(img_t), np.asarray(img_tk)
        state6d = np.asarray(state6d, dtype=np.float32).reshape(-1, 6)
        if img_t.dtype != np.uint8 or img_t.ndim != 4 or img_t.shape != img_tk.shape or len(img_t) != len(state6d):
            raise ValueError("predict expects uint8 images (B, S, S, 3) twice and states (B, 6) with the same B")
        if batch_size < 1:
            raise ValueError(f"batch_size {batch_size} must be at least 1")
        if self.needs_window_frames and (frames is None or np.shape(frames)[:2] != (len(img_t), self.horizon + 1)):
            raise ValueError(f"this policy reads the flow chained through each window: pass frames (B, "
                             f"{self.horizon + 1}, S, S, 3)")
        size = self.config.model.image_size
        steps = self.config.diffusion.inference_steps if steps is None else steps
        check_inference_steps(steps, self.config.diffusion.train_steps)
        maps = self.maps
        chunk = max(1, batch_size // len(maps))
        out = []
        for lo in range(0, len(state6d), chunk):
            hi = lo + chunk
            a, b = resize_images(img_t[lo:hi], size), resize_images(img_tk[lo:hi], size)
            flow = None
            if self.needs_window_frames:
                # Computed once and mapped, as training maps the flow of a rolled or mirrored window.
                estimator = self.config.model.flow_estimator
                flow = np.stack([scaled_flow(chained_flow(resize_images(np.asarray(w), size), estimator))
                                 for w in frames[lo:hi]])
            mapped = {"a": np.concatenate([m.images(a) for m in maps]),
                      "b": np.concatenate([m.images(b) for m in maps]),
                      "s": np.concatenate([m.poses(state6d[lo:hi]) for m in maps]).astype(np.float32)}
            flow_t = None if flow is None else torch.from_numpy(np.concatenate([m.flow(flow) for m in maps]))
            s = self.normaliser.normalise("state", torch.from_numpy(mapped["s"]).to(self.device))
            actions = self.sample_normalised(torch.from_numpy(mapped["a"]).to(self.device),
                                             torch.from_numpy(mapped["b"]).to(self.device), s, steps, seed,
                                             None if flow_t is None else flow_t.to(self.device), self.noise_draws)
            actions = self.normaliser.denormalise("action", actions.double()).cpu().numpy()
            per_map = actions.reshape(len(maps), -1, *actions.shape[1:])
            out.append(np.mean([m.unmap(x) for m, x in zip(maps, per_map, strict=True)], axis=0))
        return np.concatenate(out) if out else np.zeros((0, self.horizon, 6))

    def describe(self) -> dict[str, Any]:
        """Small summary for reports: preset, horizon, image size, parameter count, maps and noise draws averaged."""
        from endotrain.model import count_parameters

        return {"preset": self.config.preset, "horizon": self.horizon, "image_size": self.config.model.image_size,
                "parameters": count_parameters(self.model), "maps_averaged": len(self.maps),
                "noise_draws": self.noise_draws}

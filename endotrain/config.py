"""Configuration of the diffusion motion policy and its training: dataclasses, the ``paper``, ``mid`` and ``tiny``
presets.

``paper`` is the recipe of the paper's "Experimental Setup" with the architecture of docs/design.md ("The policy");
``tiny`` keeps every component at narrower widths and 48x48 images so that it trains on a CPU in minutes; ``mid``
doubles tiny's widths at 96x96 (within 30 minutes on two CPU cores for the demo session). Overrides come from a TOML
file with ``[model]``, ``[diffusion]`` and ``[train]`` tables whose keys are the field names below (but for
``[model] horizon``, which is the dataset's: ``endo build-dataset --horizon``). The options for
CPU-sized runs are off by default; docs/tuning.md holds the measurements behind the ``tiny`` and ``mid`` presets.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from endocal.artifacts import read_toml
from endocal.errors import EndoError
from endocal.validation import config_problem, setting

SPACINGS = ("leading", "trailing")
FLOW_ESTIMATORS = ("farneback", "dis", "both")
LR_SCHEDULES = ("constant", "cosine")
NORMALISATIONS = ("minmax", "zscore")
COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")


def _check_choice(setting: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise EndoError(f"{setting} = {value!r}; use {' or '.join(repr(c) for c in choices)}")


@dataclass
class ModelConfig:
    """Architecture: pair encoder, state encoder, gated fusion, 1-D conditional U-Net (docs/design.md "The policy")."""

    image_size: int = 160  # images are resized to this square size before the encoder
    horizon: int = 8  # k step actions predicted per window; training sets it to the dataset's horizon
    stem_widths: tuple[int, int] = (64, 128)  # per-image stem: 7x7/2 conv 3->w0, 3x3/2 conv w0->w1, 2 blocks at w1
    joint_width: int = 512  # joint stage: 2 blocks at 2*w1 (the concatenated pair), 3x3/2 conv -> this, 2 blocks
    visual_dim: int = 512  # length of the visual feature v
    state_branch_dim: int = 128  # each of the rotation and translation branches; s has 2x this length
    down_dims: tuple[int, ...] = (256, 512)  # U-Net level widths (Diffusion Policy's ConditionalUnet1D)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128  # sinusoidal diffusion-step embedding
    difference_image: bool = False  # the stem also sees I_{t+k} - I_t (docs/design.md's encoder: off)
    pooled_size: int = 1  # joint features pooled to this grid and flattened (docs/design.md: 1, global pooling)
    flow_input: bool = False  # the stem also sees the Farneback flow I_t -> I_{t+k} (docs/design.md's encoder: off)
    # That flow is chained through the window's intermediate frames (needs flow_input); with cache_images the
    # neighbour flows are held in RAM too, 8 bytes a pixel against the images' 3.
    chained_flow: bool = False
    # What measures that flow: "farneback" (the presets'), "dis" or "both" (endotrain.model.flow.estimators).
    flow_estimator: Literal["farneback", "dis", "both"] = "farneback"
    aux_regression: bool = False  # a linear head regresses x0 from the condition too (added to the loss, weight 1)

    def __post_init__(self) -> None:
        _check_choice("[model] flow_estimator", self.flow_estimator, FLOW_ESTIMATORS)


@dataclass
class DiffusionConfig:
    """DDIM over normalised actions (Song et al. 2021, eta = 0) with the paper's 100-step cosine schedule."""

    train_steps: int = 100
    inference_steps: int = 10
    spacing: Literal["leading", "trailing"] = "leading"  # diffusers' default (90, 80, ..., 0) or 99, 89, ..., 9
    clip_sample: bool = True  # clip x0 to [-1, 1]; requires min-max normalisation
    # Predict each window under every roll and mirror that [train] quarter_turns and mirror taught, map the
    # predictions back and average them (test-time averaging over the symmetry group; endotrain.policy).
    average_symmetries: bool = False
    # Sample each window from this many initial noises and average the x0s (a Monte-Carlo estimate of the posterior
    # mean), taking the sampler's seed out of a comparison; on mid it scored as a typical single draw (docs/tuning.md).
    noise_draws: int = 1

    def __post_init__(self) -> None:
        _check_choice("[diffusion] spacing", self.spacing, SPACINGS)


@dataclass
class TrainConfig:
    """Optimiser, schedule, augmentation and validation settings."""

    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-4
    lr_schedule: Literal["constant", "cosine"] = "constant"  # cosine decays to 0 over the run's optimiser steps
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    normalisation: Literal["minmax", "zscore"] = "minmax"  # to [-1, 1], or z-score (only with clip_sample = false)
    state_noise_rot_deg: float = 1.0  # std of the zero-mean Gaussian SE(3) noise on the input state, per axis
    state_noise_trans_mm: float = 1.0
    quarter_turns: bool = False  # augment each window by a random 90-degree roll (endotrain.data)
    reverse_windows: bool = False  # play half of the training windows backwards (endotrain.data)
    mirror: bool = False  # reflect half of the training windows left to right (endotrain.data)
    brightness_jitter: float = 0.0  # log-std of a random gain on both frames of a window (endotrain.data)
    colour_jitter: float = 0.0  # log-std of random per-channel gains on both frames of a window
    widen_range: bool = False  # min-max range over the rolled / mirrored windows too (endotrain.data.augmented_stats)
    window_stride: int = 1  # stride of the training windows
    val_stride: int = 1  # stride of the validation windows
    val_max_windows: int = 2048  # validation windows sampled per epoch (evenly spaced over the split); 0 = all
    val_seed: int = 0  # fixed seed of the validation sampler, so epochs are compared on the same noise
    ema_power: float = 0.0  # sample with an EMA of the weights, decay 1 - (1 + step)^-power (endotrain.ema); 0 = off
    num_workers: int = 2
    cache_images: bool = False  # hold every (resized) image of the split in RAM
    amp: bool = True  # bfloat16 autocast on CUDA (ignored on CPU)
    compile: str = "off"  # torch.compile mode of the training step (off, default, reduce-overhead, max-autotune)
    cpu_threads: int = 0  # torch intra-op threads on CPU; 0 = torch's default (1 avoids oversubscribing few cores)
    seed: int = 0

    def __post_init__(self) -> None:
        _check_choice("[train] lr_schedule", self.lr_schedule, LR_SCHEDULES)
        _check_choice("[train] normalisation", self.normalisation, NORMALISATIONS)
        _check_choice("[train] compile", self.compile, COMPILE_MODES)
        for key in ("brightness_jitter", "colour_jitter"):
            if not getattr(self, key) >= 0:  # also refuses nan
                raise EndoError(f"[train] {key} must be 0 (off) or a positive log-std, not {getattr(self, key)}")


@dataclass
class Config:
    """Everything that defines a run; saved resolved as ``config.json`` and inside every checkpoint."""

    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples become lists) for JSON and ``torch.load(weights_only=True)``."""
        return _plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """Inverse of :meth:`to_dict`; unknown keys raise ``EndoError``."""
        cfg = cls(preset=str(data.get("preset", "paper")))
        for section in ("model", "diffusion", "train"):
            _apply(getattr(cfg, section), data.get(section, {}), section)
        return cfg


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def _apply(section: Any, values: dict[str, Any], name: str) -> None:
    known = {f.name: f for f in dataclasses.fields(section)}
    for key, value in values.items():
        if key not in known:
            raise EndoError(f"unknown setting [{name}] {key}; known: {', '.join(sorted(known))}")
        setattr(section, key, setting(value, getattr(section, key), f"[{name}] {key}"))


PRESETS = ("paper", "mid", "tiny")


def preset(name: str) -> Config:
    """The named preset: ``paper`` (full architecture at 160x160), ``mid`` (twice tiny's widths, 96x96) or ``tiny``
    (narrow, 48x48). ``mid`` and ``tiny`` share the CPU options of docs/tuning.md: the flow input chained through
    the window's frames, a 3x3 grid, the auxiliary regression, 5 mm / 5 deg state noise, the eight rolls and
    mirrorings of each training window, sampling with the EMA of the weights and one trailing DDIM step; ``tiny``
    learns at 1e-3, ``mid`` at 2.5e-4 over the min-max range of its augmented windows and averages its prediction
    over those rolls and mirrorings."""
    if name == "paper":
        return Config(preset="paper")
    if name not in PRESETS:
        raise EndoError(f"unknown preset {name!r}; use {', '.join(PRESETS)}")
    cpu_train = {"batch_size": 32, "lr": 1e-3, "weight_decay": 1e-6, "num_workers": 0, "cache_images": True,
                 "state_noise_rot_deg": 5.0, "state_noise_trans_mm": 5.0, "ema_power": 0.75, "quarter_turns": True,
                 "mirror": True}
    cpu_model = {"flow_input": True, "chained_flow": True, "pooled_size": 3, "aux_regression": True}
    if name == "mid":
        model = ModelConfig(image_size=96, stem_widths=(16, 32), joint_width=128, visual_dim=256,
                            state_branch_dim=64, down_dims=(128, 256), step_embed_dim=64, **cpu_model)
        # mid's rate is a quarter of tiny's: at 1e-3 it sat at the mean motion for a fifth to a third of its epochs
        # (docs/tuning.md, "The learning rate of mid").
        # ... and normalises over the range of its rolled and mirrored windows (docs/tuning.md, "The min-max range").
        train = TrainConfig(epochs=20, val_max_windows=512, **{**cpu_train, "lr": 2.5e-4, "widen_range": True})
        # ... and averages its prediction over the eight maps (docs/tuning.md, "Averaging the eight maps at test time").
        diffusion = DiffusionConfig(inference_steps=1, spacing="trailing", average_symmetries=True)
    else:
        model = ModelConfig(image_size=48, stem_widths=(8, 16), joint_width=64, visual_dim=128,
                            state_branch_dim=32, down_dims=(64, 128), step_embed_dim=32, **cpu_model)
        train = TrainConfig(epochs=16, val_max_windows=256, **cpu_train)
        diffusion = DiffusionConfig(inference_steps=1, spacing="trailing")
    return Config(preset=name, model=model, diffusion=diffusion, train=train)


def load_config(preset_name: str, overrides: str | os.PathLike | None = None, seed: int | None = None,
                epochs: int | None = None) -> Config:
    """The preset with the TOML file's ``[model]``, ``[diffusion]`` and ``[train]`` values applied on top, then
    ``seed`` and ``epochs`` when given."""
    cfg = preset(preset_name)
    if overrides is not None:
        path = Path(overrides)
        data = read_toml(path, "config overrides", "give a TOML file with [model], [diffusion] or [train] tables")
        for section, values in data.items():
            if section not in ("model", "diffusion", "train") or not isinstance(values, dict):
                raise EndoError(f"{path}: unknown table [{section}]; use [model], [diffusion] or [train]")
            if section == "model" and "horizon" in values:
                raise EndoError(f"{path}: [model] horizon is the dataset's own (training takes it from its "
                                "manifest); remove it, or build the dataset with `endo build-dataset --horizon K`")
            _apply(getattr(cfg, section), values, section)
    if seed is not None:
        cfg.train.seed = seed
    if epochs is not None:
        cfg.train.epochs = epochs
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Reject combinations that cannot work, with the setting to change."""
    problem = config_problem(cfg.to_dict())
    if problem:
        raise EndoError(f"{problem}; fix the config")
    cfg.model.__post_init__()  # the TOML overrides are applied after construction
    cfg.diffusion.__post_init__()
    cfg.train.__post_init__()
    if cfg.train.normalisation == "zscore" and cfg.diffusion.clip_sample:
        raise EndoError("z-score normalisation with clip_sample = true clips real actions; set clip_sample = false")
    widths = (*cfg.model.stem_widths, cfg.model.joint_width, *cfg.model.down_dims)
    if any(w % cfg.model.n_groups for w in widths):
        raise EndoError(f"every width {widths} must be a multiple of n_groups = {cfg.model.n_groups}")
    if cfg.model.kernel_size < 1 or cfg.model.kernel_size % 2 == 0:
        # The U-Net pads by kernel_size // 2, which keeps the horizon's length only for odd kernels.
        raise EndoError(f"[model] kernel_size = {cfg.model.kernel_size} must be odd (e.g. 3 or 5)")
    if cfg.model.step_embed_dim < 4 or cfg.model.step_embed_dim % 2:
        # Half sines, half cosines over frequencies spaced by 1 / (dim / 2 - 1).
        raise EndoError(f"[model] step_embed_dim = {cfg.model.step_embed_dim} must be even and at least 4")
    if cfg.model.horizon % 2 ** (len(cfg.model.down_dims) - 1):
        raise EndoError(f"horizon {cfg.model.horizon} must be divisible by 2^(levels-1) of down_dims")
    if cfg.model.chained_flow and not cfg.model.flow_input:
        raise EndoError("[model] chained_flow = true needs flow_input = true")
    if cfg.model.chained_flow and cfg.train.reverse_windows:
        raise EndoError("[model] chained_flow is computed forwards through the frames as recorded; set [train] "
                        "reverse_windows to false")

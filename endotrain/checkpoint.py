"""Policy checkpoints: one ``torch.save`` dict of plain types, readable with ``torch.load(weights_only=True)``.

Layout (format ``endo.policy`` v1): ``config`` (Config.to_dict), ``normaliser`` (Normaliser.to_dict),
``dataset_image_size``, ``model`` (state dict of the weights a Policy samples with: the EMA when ``[train]
ema_power`` is on), ``trained_model`` (with the EMA only: the trained weights, for ``--resume``), ``optimizer`` (state
dict), ``epoch`` (epochs completed), ``history`` (metrics.csv's rows so far), ``steps`` ((epoch, step, loss) rows),
``windows`` ([train, validation] window counts), ``dataset`` (``manifest_fingerprint`` of the dataset trained on),
``best`` {``trans_mm``, ``rot_rad``, ``epoch``}, ``torch_rng`` (uint8 tensor). Written to a temporary name and
renamed.
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import Any

import torch

from endocal.artifacts import atomic_path
from endocal.errors import EndoError, no_file

CHECKPOINT_FORMAT = "endo.policy"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plain dicts/lists/numbers/tensors) atomically with the format tag added."""
    buffer = io.BytesIO()  # torch's zip writer reports a failed write as a RuntimeError without errno or file
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, buffer)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(buffer.getbuffer())
    return Path(path)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` and check its format tag."""
    return read_checkpoint(path, map_location)[0]


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[dict[str, Any], str]:
    """``load_checkpoint`` and the SHA-256 of the bytes it loaded: an artifact that names the checkpoint records
    these, not a later hash of the path, which ``endo train`` may have replaced in between (a new best.pt)."""
    path = Path(path)
    if not path.is_file():
        raise no_file(path, f"checkpoint {path} does not exist", "checkpoint file", ".pt")
    data = path.read_bytes()
    try:
        ckpt = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as err:  # a truncated or foreign file: say which, not a pickle traceback
        raise EndoError(f"{path} is not a readable endo checkpoint ({type(err).__name__}); retrain or copy it again"
                        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise EndoError(f"{path} is not an endo policy checkpoint")
    if int(ckpt.get("version", 0)) > CHECKPOINT_VERSION:
        raise EndoError(f"{path} has checkpoint version {ckpt['version']}; this endo reads up to {CHECKPOINT_VERSION}")
    return ckpt, hashlib.sha256(data).hexdigest()

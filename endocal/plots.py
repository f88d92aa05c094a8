"""The one way endo saves a matplotlib figure (headless, atomically, closed afterwards); the pictures themselves live
beside the stage that owns them (``endocal.intrinsics_plots``, ``endocal.handeye_plots``, ``endotrain.plots``,
``endotrain.eval.plots``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from endocal.artifacts import atomic_path


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (nothing half-written) and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    pyplot().close(fig)
    return Path(path)

"""endo: camera pose recovery in tracked endoscopy.

Stage one calibrates the endoscope and builds a synchronised, anchored dataset; stage two trains and evaluates
a diffusion policy that predicts short-horizon camera motion. Try `endo demo` first.
"""

from __future__ import annotations

import importlib
import os
import warnings

import typer

from cli.common import stop_cleanly_on_sigterm

# FFmpeg's own log lines ("moov atom not found", once per open attempt) would come before endo's one-line error on
# stderr; fatal ones still show. OpenCV reads this when it first opens a video; a user's own setting wins.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # "Failed to write frame" once per frame on a full disk


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  line: str | None = None) -> str:
    """A warning as one line for the user ("warning: ..."), not Python's file, line number and source line."""
    return f"warning: {message}\n"


warnings.formatwarning = _warning_line

app = typer.Typer(
    name="endo",
    help=" ".join(__doc__.split()),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts print as written: [baselines], [train, val or test] stay
)

app.callback()(stop_cleanly_on_sigterm)

# Each module registers its own commands. --help lists the single commands in this order, then the groups
# (calib, dataset, export).
for _name in ("calib", "simulate", "dataset", "train", "evaluate", "export", "view", "demo"):
    importlib.import_module(f"cli.{_name}").register(app)


if __name__ == "__main__":
    app()

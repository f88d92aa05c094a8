"""A stand-in for an SfM reconstruction that takes a minute, for the SfM worker-pool tests (a worker process
imports it by name, so it lives in a module of its own)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any


def slow_sfm_run(manifest: Any, dataset: Any, seq_id: str, seq: Any, K_sfm: Any, cfg: Any, workdir: str) -> None:
    """Sleep a minute, then leave ``<workdir>/<seq_id>.finished``."""
    time.sleep(60)
    Path(workdir, f"{seq_id}.finished").touch()

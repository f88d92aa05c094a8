"""``PoseStream``: the one in-memory form of a tracked tool's poses, whatever file they came from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class PoseStream:
    """Samples of one tracked tool.

    ``times`` (N,) seconds on the tracker clock, strictly increasing; ``T_tracker_tool`` (N, 4, 4) mm, with NaN for
    missing samples; ``ok`` (N,) bool (status beats numbers: a sample that is not OK is missing whatever values it
    carries); ``status`` (N,) the file's own status strings; ``rms`` (N,) marker-fit error in mm (NaN if absent);
    ``frame`` (N,) the tracker's frame counter where the format has one (else -1).
    """

    tool: str
    times: np.ndarray
    T_tracker_tool: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    rms: np.ndarray
    frame: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @property
    def n_ok(self) -> int:
        """Number of OK samples."""
        return int(np.count_nonzero(self.ok))

    def select(self, keep: np.ndarray) -> PoseStream:
        """A new stream with only the samples where ``keep`` is True."""
        return PoseStream(self.tool, self.times[keep], self.T_tracker_tool[keep], self.ok[keep],
                          self.status[keep], self.rms[keep], self.frame[keep], dict(self.meta))

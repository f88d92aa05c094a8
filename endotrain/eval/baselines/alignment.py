"""Sim(3) alignment of an external trajectory onto a sequence's anchored truth, one segment (sub-model) at a time."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from endocal.geometry import Sim3, umeyama
from endotrain.eval.baselines.trajectory_io import Trajectory


@dataclass
class AlignedTrajectory:
    """A trajectory mapped into the dataset's anchor frame: poses (N, 4, 4) NaN where missing, per-frame segment id
    (-1 where missing), the Sim(3) of each segment and notes on segments that could not be aligned."""

    T_anchor_camera: np.ndarray
    segment: np.ndarray
    alignments: dict[int, Sim3] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def estimated(self) -> np.ndarray:
        """(N,) True for frames that received an aligned estimate."""
        return self.segment >= 0


def align_trajectory(traj: Trajectory, T_anchor_camera: np.ndarray, valid: np.ndarray,
                     with_scale: bool = True) -> AlignedTrajectory:
    """Map each segment of ``traj`` onto the truth by Umeyama on positions (Sim(3); SE(3) without scale).

    Only frames valid in the truth take part. A segment with fewer than 3 such frames, or collinear positions,
    cannot be aligned: it is left out (its frames count as not covered) and a note says why.
    """
    n = len(T_anchor_camera)
    out = AlignedTrajectory(np.full((n, 4, 4), np.nan), np.full(n, -1, np.int64))
    valid = np.asarray(valid, dtype=bool)
    for seg in np.unique(traj.segment):
        sel = (traj.segment == seg) & valid[traj.frames]
        frames = traj.frames[sel]
        label = f"{traj.sequence}" + (f" model {seg}" if len(np.unique(traj.segment)) > 1 else "")
        if len(frames) < 3:
            out.notes.append(f"{label}: {len(frames)} registered frame(s), Sim(3) alignment needs 3 non-collinear "
                             "positions; scored as not covered")
            continue
        try:
            sim = umeyama(traj.T_world_camera[sel][:, :3, 3], T_anchor_camera[frames][:, :3, 3], with_scale)
        except ValueError:
            out.notes.append(f"{label}: registered positions are collinear, the Sim(3) alignment is not determined; "
                             "scored as not covered")
            continue
        out.T_anchor_camera[frames] = sim.apply_poses(traj.T_world_camera[sel])
        out.segment[frames] = seg
        out.alignments[int(seg)] = sim
    return out

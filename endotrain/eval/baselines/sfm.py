"""The SfM (SIFT) baseline of the paper, run for real with pycolmap: SIFT extraction, sequential matching and
global mapping (GLOMAP, ``pycolmap.global_mapping``; Pan et al., ECCV 2024), incremental mapping as a fallback.

It runs on a sequence's undistorted, FOV-masked frames with the dataset's known pinhole intrinsics held fixed. The
SIFT descriptors use domain-size pooling (DSP-SIFT; Dong and Soatto, CVPR 2015), which COLMAP's "extreme" quality
preset turns on: on the smooth mucosa of the demo sessions it registers about twice the frames of plain SIFT (test
splits of seeds 0-2: 25.7 / 32.8 / 10.2 % against 12.8 / 23.4 / 5.2 %), so the baseline is the one a researcher who
tuned COLMAP for endoscopy would run. One thread by default: COLMAP's threaded extraction, matching and mapping
are not deterministic (identical runs differed by up to 4 points of a test split's coverage and 38 of a texture
quartile's); on one thread a rerun gives the same trajectories. pycolmap is the optional extra
``endo[baselines]``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endocal.textfile import write_image
from endotrain.eval.baselines.trajectory_io import Trajectory, read_colmap_trajectory

MISSING_NOTE = ("pycolmap is not installed, so the SfM baseline is skipped; to run it: pip install -e '.[baselines]' "
                "in endo's checkout (or pip install pycolmap)")


def pycolmap_missing() -> str | None:
    """None when pycolmap imports, else the one-line note to show instead of the SfM rows."""
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        return MISSING_NOTE
    return None


@dataclass
class SfMResult:
    """One sequence's SfM run: the segmented trajectory (one segment per sub-model), mapper used and runtime."""

    trajectory: Trajectory
    mapper: str
    runtime_s: float
    models: int


def run_sfm(images: np.ndarray, mask: np.ndarray, K: np.ndarray, sequence: str, frames: np.ndarray | None = None,
            workdir: str | os.PathLike | None = None, mapper: str = "global", overlap: int = 10,
            num_threads: int = 1, stage: Callable[[str], None] | None = None) -> SfMResult:
    """Reconstruct one sequence with pycolmap and return its registered camera poses.

    ``images`` (N, S, S, 3) uint8 RGB, ``mask`` (S, S) bool FOV, ``K`` the 3x3 pinhole matrix of the undistorted
    images (OpenCV pixel centres; COLMAP's are offset by half a pixel). ``frames`` selects which frames to use
    (default all). Models are written under ``workdir/models/N`` (binary, largest first) and read back with the
    project's own reader, so what is scored is exactly what a user would import. ``stage(name)`` is told each
    stage as it starts (writing images, SIFT features, sequential matching, global / incremental mapping).
    ``num_threads`` is COLMAP's (-1: every core, faster but not reproducible from run to run).
    """
    import cv2
    import pycolmap

    frames = np.arange(len(images)) if frames is None else np.asarray(frames, dtype=np.int64)
    own_tmp = workdir is None
    root = Path(tempfile.mkdtemp(prefix=f"endo-sfm-{sequence}-")) if own_tmp else Path(workdir)
    image_dir = root / "images"
    database = root / "database.db"
    # A rerun starts clean: no stale images (frames an earlier run used), database rows or sub-models.
    database.unlink(missing_ok=True)
    for stale in (image_dir, root / "sparse", root / "models"):
        shutil.rmtree(stale, ignore_errors=True)
    mask_path = root / "mask.png"
    stage = stage or (lambda _name: None)
    # COLMAP logs every image at INFO level; keep only errors while it runs.
    loglevel = pycolmap.logging.minloglevel
    try:
        image_dir.mkdir(parents=True, exist_ok=True)
        stage("writing images")
        for i in frames:
            write_image(image_dir / f"{int(i):06d}.png", cv2.cvtColor(images[i], cv2.COLOR_RGB2BGR))
        write_image(mask_path, np.asarray(mask, dtype=np.uint8) * 255)
        pycolmap.logging.minloglevel = 2
        models, used, runtime = _reconstruct(root, image_dir, mask_path, database, K, mapper, overlap, num_threads,
                                              stage)
        pycolmap.logging.minloglevel = loglevel
        # Rewrite every model as binary in models/N in a fixed order (largest first), whatever the mapper wrote.
        ordered = sorted((r for r in models.values() if r.num_reg_images() > 0), key=lambda r: -r.num_reg_images())
        out = root / "models"
        for n, rec in enumerate(ordered):
            (out / str(n)).mkdir(parents=True, exist_ok=True)
            rec.write_binary(str(out / str(n)))
        if ordered:
            traj = read_colmap_trajectory(out, sequence, len(images))
        else:
            traj = Trajectory(sequence, np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros(0, np.int64), str(root))
    finally:
        pycolmap.logging.minloglevel = loglevel
        if own_tmp:
            shutil.rmtree(root, ignore_errors=True)
        else:
            # What stays in a workdir (a report's sfm/<seq>/) is the gated models, also after a failure: the PNGs,
            # the database and the mapper's own output are a copy of the video several times over.
            for scratch in (image_dir, root / "sparse"):
                shutil.rmtree(scratch, ignore_errors=True)
            database.unlink(missing_ok=True)
            mask_path.unlink(missing_ok=True)
    return SfMResult(traj, used, runtime, len(ordered))


def _deregister_weak_images(rec: Any, min_points: int) -> int:
    """Deregister the images of ``rec`` seen by fewer than ``min_points`` 3-D points, until none is left (a
    deregistered image takes the points it shared with its neighbours, which can then fall below the bar);
    returns how many."""
    removed = 0
    while weak := [rec.images[i] for i in rec.reg_image_ids() if rec.images[i].num_points3D < min_points]:
        for image in weak:
            rec.deregister_frame(image.frame_id)
        removed += len(weak)
    return removed


def _reconstruct(root: Path, image_dir: Path, mask_path: Path, database: Path, K: np.ndarray, mapper: str,
                 overlap: int, num_threads: int, stage: Callable[[str], None]) -> tuple[dict[int, Any], str, float]:
    """SIFT extraction, sequential matching and mapping; returns the models, the mapper used and the runtime (s)."""
    import pycolmap

    start = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"
    reader.camera_mask_path = str(mask_path)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = num_threads
    extraction.use_gpu = False
    extraction.sift.domain_size_pooling = True
    stage("SIFT features")
    pycolmap.extract_features(database, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    stage("sequential matching")
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    sparse = root / "sparse"
    sparse.mkdir(exist_ok=True)
    used = mapper
    if mapper == "global" and hasattr(pycolmap, "global_mapping"):
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = num_threads
        options.random_seed = 0
        options.mapper.bundle_adjustment.refine_focal_length = False
        options.mapper.bundle_adjustment.refine_principal_point = False
        options.mapper.bundle_adjustment.refine_extra_params = False
        options.mapper.global_positioning.use_gpu = False
        stage("global mapping")
        models = pycolmap.global_mapping(database, image_dir, sparse, options)
        # The incremental mapper registers an image only on >= 30 pose inliers; the global one keeps every image of
        # the view graph, also those with no triangulated feature at all (measured on a smooth-walled sequence:
        # 0-29 points per image, against 140-260 on textured ones). An image counts as registered here only when
        # it sees as many 3-D points as the pipeline asks matches of an image pair (min_num_matches, 15).
        for rec in models.values():
            _deregister_weak_images(rec, options.min_num_matches)
    else:
        used = "incremental"
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = num_threads
        options.random_seed = 0
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        stage("incremental mapping")
        models = pycolmap.incremental_mapping(database, image_dir, sparse, options)
    return models, used, time.perf_counter() - start

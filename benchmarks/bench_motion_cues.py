"""How much of the window motion the frames and the state carry, on the test split of built datasets (issue 13).

Run: ``python benchmarks/bench_motion_cues.py RUN [RUN ...] [--horizon 8] [--size 160]``, each RUN the output folder
of ``endo demo`` (or any folder with ``dataset/`` and, optionally, ``report/windows.csv``).

A policy can only beat the constant-mean-motion predictor by what its inputs say about the motion. This prints, for
each run, the mean window RPE (translation mm / rotation deg) on the test split of simple estimators fitted on the
training split, each with its ratio to the constant mean motion in translation:

- ``flow ridge``: ridge regression of the window motion (6D) on Farneback's dense optical flow from ``I_t`` to
  ``I_{t+w}`` at ``--size`` px, averaged over an 8 x 8 grid, with the mean brightness on a 4 x 4 grid (the lamp
  travels with the scope, so brightness stands in for distance); the ridge weight is picked on the validation split.
- ``state kNN``: the mean motion of the k nearest training states (anchored poses; k picked on validation).
- ``two-view``: rotation only, from the essential matrix of the dense flow with the dataset's K (RANSAC, 1 px), as a
  feature-free geometric method would get it, next to the identity's rotation error.
- from ``report/windows.csv`` when present: the policy's ratio, and that of an oracle that takes, on each window
  SfM-SIFT registered, the smaller of SfM's and the constant mean motion's errors, and the mean motion's elsewhere (an
  upper bound on what a policy that matched SfM on its windows and fell back to the mean elsewhere would reach).

These estimators show a lower bound on what the inputs carry; a trained network may extract more. When they sit at
the mean motion, a policy's margin over it has to come from cues that dense flow and a state lookup miss. The
median and the worst run follow the per-run rows.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from endocal.dataset.contract import load_manifest, window_starts
from endocal.dataset.shard import read_shard
from endocal.geometry import geodesic_angle, matrix_to_pose6d, pose6d_to_matrix, relative

FLOW_GRID = 8
BRIGHT_GRID = 4
RIDGE_WEIGHTS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
NEIGHBOURS = (5.0, 20.0, 50.0, 200.0)


def _undistorted_K(manifest: dict, size: int) -> np.ndarray:
    """The dataset's pinhole K rescaled to ``size`` px (OpenCV pixel centres)."""
    scale = size / manifest["camera_undistorted"]["image_size"][0]
    K = np.array(manifest["camera_undistorted"]["K"], dtype=np.float64)
    K[:2] *= scale
    K[:2, 2] += 0.5 * scale - 0.5
    return K


def _two_view_R(flow: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``R_tk_t`` from the essential matrix of a dense flow sampled on a 6 px grid inside the FOV (RANSAC, 1 px);
    the identity when the estimate is degenerate."""
    size = flow.shape[0]
    ys, xs = np.mgrid[8:size - 8:6, 8:size - 8:6]
    pts = np.c_[xs.ravel(), ys.ravel()].astype(np.float32)
    pts = pts[np.hypot(pts[:, 0] - size / 2, pts[:, 1] - size / 2) < 0.44 * size]
    moved = pts + flow[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    try:
        E, inliers = cv2.findEssentialMat(pts, moved, K, cv2.RANSAC, 0.999, 1.0)
    except cv2.error:  # OpenCV's 5-point solver asserts on degenerate samples
        return np.eye(3)
    if E is None or E.shape[0] < 3:
        return np.eye(3)
    return cv2.recoverPose(E[:3], pts, moved, K, mask=inliers)[1]


def _split(root: Path, split: str, horizon: int, size: int, two_view: bool = False) -> dict[str, np.ndarray]:
    """Features ``x``, states, window motions ``T_t_{t+w}`` (W, 4, 4) and, with ``two_view``, the two-view rotation
    error (deg) of every valid window of one split."""
    manifest = load_manifest(root)
    K = _undistorted_K(manifest, size)
    wanted = set(manifest["splits"][split])
    feats, states, motions, two_view_deg = [], [], [], []
    for entry in manifest["shards"]:
        if entry["sequence"] not in wanted:
            continue
        seq = read_shard(root / entry["path"])
        grey = [cv2.cvtColor(cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
                for im in seq.images]
        for t in window_starts(seq.valid, horizon):
            a, b = grey[t], grey[t + horizon]
            flow = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 4, 15, 3, 5, 1.1, 0)
            feats.append(np.r_[cv2.resize(flow / size, (FLOW_GRID, FLOW_GRID), interpolation=cv2.INTER_AREA).ravel(),
                               cv2.resize(a.astype(np.float32) / 255, (BRIGHT_GRID, BRIGHT_GRID),
                                          interpolation=cv2.INTER_AREA).ravel()])
            states.append(matrix_to_pose6d(seq.pose[t]))
            motions.append(relative(seq.pose[t], seq.pose[t + horizon]))
            if two_view:
                two_view_deg.append(float(np.degrees(geodesic_angle(_two_view_R(flow, K).T, motions[-1][:3, :3]))))
    if not motions:
        raise SystemExit(f"{root}: the {split} split has no window of {horizon + 1} valid frames")
    return {"x": np.array(feats), "state": np.array(states), "motion": np.array(motions),
            "two_view_deg": np.array(two_view_deg)}


def _errors(pred6d: np.ndarray, motion: np.ndarray) -> tuple[float, float]:
    """Mean translation (mm) and rotation (deg) error of 6D window motions against true ones."""
    T_pred = pose6d_to_matrix(pred6d)
    trans = np.linalg.norm(T_pred[:, :3, 3] - motion[:, :3, 3], axis=1)
    rot = np.degrees(geodesic_angle(T_pred[:, :3, :3], motion[:, :3, :3]))
    return float(trans.mean()), float(rot.mean())


Predictor = Callable[[np.ndarray], np.ndarray]


def _ridge(x: np.ndarray, y: np.ndarray, weight: float) -> Predictor:
    """Ridge regression on standardised features (penalty ``weight`` per sample), the intercept unpenalised."""
    mean, scale = x.mean(0), x.std(0) + 1e-9
    a = np.c_[(x - mean) / scale, np.ones(len(x))]
    penalty = np.diag(np.r_[np.full(x.shape[1], weight * len(x)), 0.0])
    w = np.linalg.solve(a.T @ a + penalty, a.T @ y)
    return lambda q: np.c_[(q - mean) / scale, np.ones(len(q))] @ w


def _knn(states: np.ndarray, y: np.ndarray, k: int) -> Predictor:
    """Mean target of the ``k`` nearest training states (standardised Euclidean distance)."""
    scale = states.std(0) + 1e-9

    def predict(q: np.ndarray) -> np.ndarray:
        d = (((q[:, None, :] - states[None]) / scale) ** 2).sum(-1)
        return y[np.argsort(d, axis=1)[:, :int(k)]].mean(1)

    return predict


def _pick(fit: Callable[[np.ndarray, np.ndarray, float], Predictor], options: tuple[float, ...],
          train: dict[str, np.ndarray], val: dict[str, np.ndarray], key: str) -> Predictor:
    """The fitted predictor whose option gives the lowest validation translation error."""
    y = matrix_to_pose6d(train["motion"])
    fitted = [fit(train[key], y, option) for option in options]
    return min(fitted, key=lambda f: _errors(f(val[key]), val["motion"])[0])


def _report_ratios(run: Path) -> tuple[float, float, float] | None:
    """(policy / mean motion, best-of(SfM, mean motion) / mean motion, share of windows SfM scored) from windows.csv."""
    path = run / "report" / "windows.csv"
    if not path.is_file():
        return None
    by_window: dict[tuple[str, str], dict[str, float]] = defaultdict(dict)
    with path.open() as f:
        for row in csv.DictReader(f):
            by_window[(row["sequence"], row["start"])][row["method"]] = float(row["trans_mm"])
    rows = list(by_window.values())
    mean_motion = np.array([r["Constant mean motion"] for r in rows])
    policy = next((m for m in rows[0] if m.startswith("Policy")), None)
    ratio = np.mean([r[policy] for r in rows]) / mean_motion.mean() if policy else float("nan")
    best = np.mean([min(r.get("SfM (SIFT)", np.inf), r["Constant mean motion"]) for r in rows]) / mean_motion.mean()
    return float(ratio), float(best), 100.0 * np.mean(["SfM (SIFT)" in r for r in rows])


def measure(run: Path, horizon: int, size: int) -> dict[str, float]:
    """Every figure of the table for one run."""
    root = run / "dataset"
    train, val = (_split(root, s, horizon, size) for s in ("train", "val"))
    test = _split(root, "test", horizon, size, two_view=True)
    mean6d = matrix_to_pose6d(train["motion"]).mean(0)
    base_t, base_r = _errors(np.repeat(mean6d[None], len(test["motion"]), 0), test["motion"])
    flow = _pick(_ridge, RIDGE_WEIGHTS, train, val, "x")
    knn = _pick(_knn, NEIGHBOURS, train, val, "state")
    flow_t, flow_r = _errors(flow(test["x"]), test["motion"])
    knn_t, knn_r = _errors(knn(test["state"]), test["motion"])
    out = {"windows": len(test["motion"]), "mean motion mm": base_t, "mean motion deg": base_r,
           "flow ridge mm": flow_t, "flow ridge deg": flow_r, "flow ridge x": flow_t / base_t,
           "state kNN mm": knn_t, "state kNN deg": knn_r, "state kNN x": knn_t / base_t,
           "two-view deg": float(test["two_view_deg"].mean()),
           "identity deg": float(np.degrees(geodesic_angle(test["motion"][:, :3, :3])).mean())}
    ratios = _report_ratios(run)
    if ratios:
        out.update({"policy x": ratios[0], "best of SfM/mean x": ratios[1], "SfM windows %": ratios[2]})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="endo demo output folders (with dataset/)")
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--size", type=int, default=160, help="image side for the flow (px)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    results = {str(run): measure(run, args.horizon, args.size) for run in args.runs}
    names = list(next(iter(results.values())))
    print(f"motion cues on the test split, w = {args.horizon}, flow at {args.size} px")
    print("| figure | " + " | ".join(Path(r).name for r in results) + " | median | worst |")
    print("|---" * (len(results) + 3) + "|")
    for name in names:
        values = np.array([r.get(name, np.nan) for r in results.values()], float)
        worst = np.nanmin(values) if name.startswith(("SfM", "windows")) else np.nanmax(values)
        cells = [f"{v:.3g}" for v in values] + [f"{np.nanmedian(values):.3g}", f"{worst:.3g}"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

"""How much of the window motion the true image motion carries, against the flow estimated from the rendered frames.

Run: ``python benchmarks/bench_flow_truth.py [--seeds 0-2] [--sequences 16] [--frames 100] [--horizon 8]``.

``bench_motion_cues.py`` shows that the demo's frames carry little of the motion to simple estimators. This asks
why: whether the geometry of these sessions leaves the motion hard to read, or whether the rendered appearance
does not let the image motion be measured. Per seed it renders ``--sequences`` nasal sequences as ``endo simulate``
does (the demo camera, its sinus motion, lens schedule, motion blur and sensor noise) and, for every second window
``(t, t + w)``:

- the true image motion of a 16 x 16 grid of pixels inside the FOV, from the rendered depth at ``t`` (points hidden
  at ``t + w`` are left out);
- the flow estimated from the two frames: Farneback as the `tiny` model computed it before ``[model] chained_flow``
  (48 px) and as ``bench_motion_cues.py`` does (160 px), and DIS (OpenCV's medium preset, 160 px);
- the flow chained through the window's frames as the `tiny` model computes it now
  (``endotrain.model.flow.chained_flow``, Farneback between neighbouring frames at 48 px).

It prints each estimator's endpoint error against the truth (px at 256), and the window translation error, as a
ratio to the constant mean motion, of a ridge regression and of a small MLP (2 x 256, GELU) from each flow on the
8 x 8 sub-grid to the window motion, fitted on the first 10/16 of the sequences, the ridge weight and the MLP's
weight decay picked on the next 2/16, scored on the last 4/16. The median and worst seed follow the per-seed rows.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from bench_handeye_seeds import parse_seeds  # the script's folder is on sys.path

from endocal.geometry import invert, matrix_to_pose6d
from endotrain.model.flow import compose_flows, step_flows

GRID = 16
ESTIMATORS = ("farneback 48 px", "farneback 160 px", "DIS 160 px")
CHAINED = "chained farneback 48 px"
RIDGE_WEIGHTS = (1.0, 10.0, 100.0, 1000.0, 10000.0)
WEIGHT_DECAYS = (1e-2, 1e-1)


def render_windows(seed: int, sequences: int, frames: int, horizon: int) -> dict[str, np.ndarray]:
    """Rendered RGB frame pairs, true grid flow and visibility, window motions (pose6d) and sequence numbers."""
    from endocal.sim.lens import lens_schedule
    from endocal.sim.motion import image_motion_px, sinus_motion
    from endocal.sim.nasal import build_nasal_scene
    from endocal.sim.presets import make_camera
    from endocal.sim.render import EndoscopeRenderer
    from endocal.sim.scene import make_textures

    rng = np.random.default_rng(seed)
    camera = make_camera("pinhole", 256, rng)
    renderer = EndoscopeRenderer(camera)
    textures = make_textures(rng)
    ticks = np.linspace(24, camera.width - 24, GRID)
    grid = np.stack(np.meshgrid(ticks, ticks), -1).reshape(-1, 2)
    px = grid.astype(np.int64)
    out: dict[str, list] = {k: [] for k in ("a", "b", "flow", "chained", "visible", "motion", "sequence")}
    for k in range(sequences):
        side, phase = (("left", "pre"), ("right", "post"))[k % 2]
        scene = build_nasal_scene(rng, side, phase, textures=textures)
        motion = sinus_motion(rng, scene, (frames + 10) / 30.0)
        lens = lens_schedule(rng, frames, 30.0, camera.width, False)
        renderer.exposure = None
        T_world_camera = motion.pose(np.arange(frames) / 30.0)
        images, depths, depth = [], [], 10.0
        for i in range(frames):
            before, after = motion.pose(np.array([i / 30.0 - 0.01, i / 30.0 + 0.01]))
            frame = renderer.render(scene, T_world_camera[i], rng, blur_px=image_motion_px(camera.K, before, after,
                                                                                          depth), lens=lens[i])
            depth = float(np.median(frame.depth[renderer.in_fov]))
            images.append(cv2.cvtColor(frame.image, cv2.COLOR_BGR2RGB))
            depths.append(frame.depth)
        small = np.stack([cv2.resize(im, (48, 48), interpolation=cv2.INTER_AREA) for im in images])
        steps = step_flows(small)
        at = np.clip((grid * 48 / camera.width).astype(np.int64), 0, 47)
        for t in range(0, frames - horizon, 2):
            T_t_tw = invert(T_world_camera[t]) @ T_world_camera[t + horizon]
            d = depths[t][px[:, 1], px[:, 0]].astype(np.float64)
            points_t = renderer.rays[px[:, 1], px[:, 0]].astype(np.float64) * d[:, None]
            points_tw = points_t @ invert(T_t_tw)[:3, :3].T + invert(T_t_tw)[:3, 3]
            ahead = (d > 0) & (points_tw[:, 2] > 0.1)
            moved = np.where(ahead[:, None], camera.project(np.where(ahead[:, None], points_tw, 1.0)), -1.0)
            end = np.round(moved).astype(np.int64)
            visible = ahead & (end >= 0).all(1) & (end < camera.width).all(1)
            visible[visible] &= renderer.in_fov[end[visible, 1], end[visible, 0]]
            # Not hidden at t + w: the rendered depth there matches the point's (renderer depths are along rays
            # of unit z for the pinhole model).
            seen = depths[t + horizon][end[visible, 1], end[visible, 0]]
            ray_z = renderer.rays[end[visible, 1], end[visible, 0], 2]
            visible[visible] &= np.abs(seen * ray_z - points_tw[visible, 2]) < 0.05 * points_tw[visible, 2] + 0.2
            out["chained"].append(compose_flows(steps[t:t + horizon])[at[:, 1], at[:, 0]] * camera.width / 48)
            out["a"].append(images[t])
            out["b"].append(images[t + horizon])
            out["flow"].append(np.where(visible[:, None], moved - grid, 0.0))
            out["visible"].append(visible)
            out["motion"].append(matrix_to_pose6d(T_t_tw[None])[0])
            out["sequence"].append(k)
    return {k: np.array(v) for k, v in out.items()} | {"grid": grid, "fov": renderer.in_fov}


def estimated_flow(name: str, a: np.ndarray, b: np.ndarray, grid: np.ndarray, side: int) -> np.ndarray:
    """Flow (G, 2) in px of the ``side``-px source from RGB frames ``a`` to ``b``, sampled at ``grid``."""
    size = int(name.split()[1])
    ga, gb = (cv2.cvtColor(cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
              for im in (a, b))
    if name.startswith("farneback"):
        # The tiny model's settings (endotrain.model.flow) at 48 px, bench_motion_cues' at 160 px.
        window = max(5, size // 8) if size < 100 else 15
        levels = 3 if size < 100 else 4
        flow = cv2.calcOpticalFlowFarneback(ga, gb, None, 0.5, levels, window, 3, 5, 1.1, 0)
    else:
        flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(ga, gb, None)
    at = np.clip((grid * size / side).astype(np.int64), 0, size - 1)
    return flow[at[:, 1], at[:, 0]] * side / size


def _ridge_error(x: np.ndarray, y: np.ndarray, parts: tuple[np.ndarray, ...]) -> float:
    """Test translation error (mm) of a ridge regression, its weight picked on validation."""
    train, val, test = parts
    mean, scale = x[train].mean(0), x[train].std(0) + 1e-9
    z = np.c_[(x - mean) / scale, np.ones(len(x))]

    def fit(weight: float) -> np.ndarray:
        penalty = np.diag(np.r_[np.full(x.shape[1], weight), 0.0])
        return np.linalg.solve(z[train].T @ z[train] + penalty, z[train].T @ y[train])

    best = min((fit(w) for w in RIDGE_WEIGHTS), key=lambda w: _trans_error(z[val] @ w, y[val]))
    return _trans_error(z[test] @ best, y[test])


def _mlp_error(x: np.ndarray, y: np.ndarray, parts: tuple[np.ndarray, ...], epochs: int = 150) -> float:
    """Test translation error (mm) of a 2 x 256 MLP (AdamW, dropout 0.2), its weight decay picked on validation."""
    import torch

    train, val, test = parts
    mean, scale = x[train].mean(0), x[train].std(0) + 1e-9
    y_mean, y_scale = y[train].mean(0), y[train].std(0) + 1e-9
    xt = torch.tensor((x - mean) / scale, dtype=torch.float32)
    yt = torch.tensor((y - y_mean) / y_scale, dtype=torch.float32)
    results = []
    for decay in WEIGHT_DECAYS:
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.GELU(), torch.nn.Dropout(0.2),
                                  torch.nn.Linear(256, 256), torch.nn.GELU(), torch.nn.Linear(256, 6))
        opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=decay)
        rows = torch.tensor(train)
        for _ in range(epochs):
            net.train()
            for batch in rows[torch.randperm(len(rows))].split(64):
                loss = ((net(xt[batch]) - yt[batch]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        net.eval()
        with torch.no_grad():
            pred = net(xt).numpy() * y_scale + y_mean
        results.append((_trans_error(pred[val], y[val]), _trans_error(pred[test], y[test])))
    return min(results)[1]


def _trans_error(pred6d: np.ndarray, true6d: np.ndarray) -> float:
    return float(np.linalg.norm(pred6d[:, 3:] - true6d[:, 3:], axis=1).mean())


def measure(seed: int, sequences: int, frames: int, horizon: int) -> dict[str, float]:
    """Every figure of one seed's row."""
    started = time.perf_counter()
    data = render_windows(seed, sequences, frames, horizon)
    rendered = time.perf_counter() - started
    seq, y = data["sequence"], data["motion"]
    parts = (np.flatnonzero(seq < sequences * 10 // 16),
             np.flatnonzero((seq >= sequences * 10 // 16) & (seq < sequences * 12 // 16)),
             np.flatnonzero(seq >= sequences * 12 // 16))
    base = _trans_error(np.repeat(y[parts[0]].mean(0)[None], len(y), 0)[parts[2]], y[parts[2]])
    sub = np.zeros((GRID, GRID), bool)
    sub[::2, ::2] = True
    sub = sub.ravel()
    vis = data["visible"]
    true_flow = data["flow"]
    out = {"windows": float(len(y)), "test windows": float(len(parts[2])), "mean motion mm": base,
           "true |flow| median px": float(np.median(np.linalg.norm(true_flow[vis], axis=1)))}
    flows = {"true": true_flow}
    for name in ESTIMATORS:
        flows[name] = np.array([estimated_flow(name, a, b, data["grid"], data["fov"].shape[0])
                                for a, b in zip(data["a"], data["b"], strict=True)])
    flows[CHAINED] = data["chained"]
    for name in (*ESTIMATORS, CHAINED):
        err = np.linalg.norm(flows[name][vis] - true_flow[vis], axis=1)
        out[f"{name}: EPE median px"] = float(np.median(err))
        out[f"{name}: EPE mean px"] = float(err.mean())
    for name, flow in flows.items():
        x = np.clip(flow[:, sub], -80, 80).reshape(len(flow), -1)
        out[f"{name}: ridge x"] = _ridge_error(x, y, parts) / base
        out[f"{name}: MLP x"] = _mlp_error(x, y, parts) / base
    out["render s"] = rendered
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-2", help="seeds, e.g. 0-2 or 0,3")
    parser.add_argument("--sequences", type=int, default=16)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=8)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    seeds = parse_seeds(args.seeds)
    results = {}
    for seed in seeds:
        results[seed] = measure(seed, args.sequences, args.frames, args.horizon)
        print(f"seed {seed} done", flush=True)
    names = list(results[seeds[0]])
    print(f"true image motion vs estimated flow, w = {args.horizon}, {args.sequences} sequences x {args.frames} frames")
    print("| figure | " + " | ".join(f"seed {s}" for s in seeds) + " | median | worst |")
    print("|---" * (len(seeds) + 3) + "|")
    for name in names:
        values = np.array([results[s][name] for s in seeds])
        cells = [f"{v:.3g}" for v in values] + [f"{np.median(values):.3g}", f"{values.max():.3g}"]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

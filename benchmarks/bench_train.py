"""Training and inference throughput of the motion policy for the ``tiny`` and ``paper`` presets (or ``mid``).

Prints, per preset: parameters; training samples/s (the EMA update of the weights included where the preset has
one, and its share of the step); data-loader windows/s against what the training step consumes
(the loader must deliver at least 3x); inference latency per window at the preset's own, 10 and 100 DDIM steps
(batch 1, the model alone: the chained flow given, one pass), and at the preset's own end to end as ``endo eval``
predicts (``Policy.predict`` on uint8 frames: the chained flow computed, the rolls and mirrors averaged where the
preset averages them); batched inference windows/s. Runs on a synthetic dataset at the dataset size of 160x160
(tests/_synthetic.py).

    python benchmarks/bench_train.py [--presets tiny mid paper] [--paper-steps 1] [--device cpu] [--threads N]
        [--compile MODE]

``--compile`` times the training step under ``torch.compile`` (``[train] compile``); its first steps, which compile,
are warm-up and not timed.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _synthetic import make_dataset  # noqa: E402

from endocal.dataset.contract import load_manifest  # noqa: E402
from endotrain.config import COMPILE_MODES, preset  # noqa: E402
from endotrain.data import Normaliser, TrainingNoise, WindowDataset, images_to_tensor  # noqa: E402
from endotrain.diffusion import DDIM  # noqa: E402
from endotrain.ema import WeightAverage  # noqa: E402
from endotrain.model import MotionPolicyNet, count_parameters  # noqa: E402
from endotrain.policy import Policy  # noqa: E402


def _train_rate(net: MotionPolicyNet, loader: torch.utils.data.DataLoader, norm: Normaliser, steps: int,
                device: torch.device, compile_mode: str = "off", ema_power: float = 0.0) -> tuple[float, float]:
    """Samples/s of full optimiser steps, with the EMA update where the preset has one, and the share of the step
    time that update takes (warm-up steps not timed: one, or three under torch.compile)."""
    ddim = DDIM()
    ema = WeightAverage(net, ema_power) if ema_power > 0 else None
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    step_net = net if compile_mode == "off" else torch.compile(net, mode=compile_mode)
    warm_up = 1 if compile_mode == "off" else 3
    # The loader is gone through again as often as the steps need (the synthetic dataset has few batches).
    batches = (batch for _ in iter(int, 1) for batch in loader)
    seen, elapsed, ema_elapsed = 0, 0.0, 0.0
    for i in range(steps + warm_up):
        batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
        t0 = time.perf_counter()
        x0 = norm.normalise("action", batch["action"])
        pred, aux = step_net(ddim.add_noise(x0, batch["eps"], batch["t"]), batch["t"], images_to_tensor(batch["img_t"]),
                        images_to_tensor(batch["img_tk"]), norm.normalise("state", batch["state"]), with_aux=True,
                        flow=batch.get("flow"))
        loss = torch.nn.functional.mse_loss(pred, x0)
        if aux is not None:
            loss = loss + torch.nn.functional.mse_loss(aux, x0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.type == "cuda":
            # The step runs asynchronously: without this wait its GPU time would be counted as the EMA update's.
            torch.cuda.synchronize()
        t_ema = time.perf_counter()
        if ema is not None:
            ema.update(net, i)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warm_up:
            elapsed += time.perf_counter() - t0
            ema_elapsed += time.perf_counter() - t_ema
            seen += len(x0)
    return seen / elapsed, ema_elapsed / elapsed


def _loader_rate(loader: torch.utils.data.DataLoader, batches: int) -> float:
    """Windows/s the DataLoader delivers (first batch, which starts the workers, not timed)."""
    it = iter(loader)
    next(it)
    t0 = time.perf_counter()
    n = sum(len(next(it)["action"]) for _ in range(batches))
    return n / (time.perf_counter() - t0)


def _predict_latency(policy: Policy, root: Path, reps: int = 3) -> float:
    """Milliseconds per window of ``Policy.predict`` at batch 1 on the first test window's uint8 frames."""
    from endocal.dataset.shard import read_shard_arrays

    manifest = load_manifest(root)
    shard = next(s for s in manifest["shards"] if s["sequence"] in manifest["splits"]["test"])
    arrays = read_shard_arrays(root / shard["path"], ("images", "pose6d"))
    k = policy.horizon
    frames = arrays["images"][None, :k + 1]
    args = (frames[:, 0], frames[:, k], arrays["pose6d"][None, 0])
    window = frames if policy.needs_window_frames else None
    policy.predict(*args, frames=window)
    t0 = time.perf_counter()
    for _ in range(reps):
        policy.predict(*args, frames=window)
    return (time.perf_counter() - t0) / reps * 1e3


def bench(name: str, root: Path, train_steps: int, device: torch.device, compile_mode: str = "off") -> None:
    cfg = preset(name)
    manifest = load_manifest(root)
    norm = Normaliser(manifest["stats"])
    noise = TrainingNoise(math.radians(1.0), 1.0, 100, 0)
    ds = WindowDataset(root, "train", 8, cfg.model.image_size, cache=cfg.train.cache_images, noise=noise,
                       chained_flow=cfg.model.chained_flow)
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.train.batch_size, shuffle=True,
                                         num_workers=cfg.train.num_workers, drop_last=True,
                                         pin_memory=device.type == "cuda")
    torch.manual_seed(0)
    net = MotionPolicyNet(cfg.model).to(device)
    rate, ema_share = _train_rate(net, loader, norm, train_steps, device, compile_mode, cfg.train.ema_power)
    load = _loader_rate(loader, max(2, min(8, len(loader) - 1)))
    policy = Policy(net, norm, cfg, device)
    item = ds[0]
    a, b = item["img_t"][None].to(device), item["img_tk"][None].to(device)
    flow = item["flow"][None].to(device) if "flow" in item else None
    s = norm.normalise("state", item["state"][None].to(device))
    latency = {}
    own = cfg.diffusion.inference_steps
    for steps in sorted({own, 10, 100}):
        policy.sample_normalised(a, b, s, steps, 0, flow)
        t0 = time.perf_counter()
        reps = 3
        for _ in range(reps):
            policy.sample_normalised(a, b, s, steps, 0, flow)
        latency[steps] = (time.perf_counter() - t0) / reps * 1e3
    end_to_end = _predict_latency(policy, root)
    batch = 64 if name == "tiny" or device.type == "cuda" else 16
    big = next(iter(torch.utils.data.DataLoader(ds, batch_size=batch)))
    bs = norm.normalise("state", big["state"].to(device))
    t0 = time.perf_counter()
    policy.sample_normalised(big["img_t"].to(device), big["img_tk"].to(device), bs, 10, 0,
                             big["flow"].to(device) if "flow" in big else None)
    batched = batch / (time.perf_counter() - t0)
    own_latency = "" if own in (10, 100) else f"{latency[own]:7.1f} ms @{own} ({cfg.diffusion.spacing}, the preset's), "
    maps = len(policy.maps)
    print(f"{name:6s} params {count_parameters(net) / 1e6:6.2f} M | train {rate:7.1f} samples/s "
          f"({cfg.train.batch_size / rate:6.2f} s/step, {train_steps} steps, EMA update {100 * ema_share:4.1f} %) | "
          f"loader {load:8.1f} windows/s "
          f"(ratio {load / rate:6.1f}, workers {cfg.train.num_workers}, cache {cfg.train.cache_images}) | "
          f"latency/window, model alone {own_latency}{latency[10]:7.1f} ms @10, {latency[100]:7.1f} ms @100 DDIM steps"
          f"; end to end {end_to_end:7.1f} ms @{own} (flow computed, {maps} map{'s' if maps > 1 else ''} averaged) | "
          f"batched ({batch}) {batched:7.1f} windows/s @10", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--tiny-steps", type=int, default=10)
    parser.add_argument("--paper-steps", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--compile", default="off", choices=COMPILE_MODES, help="torch.compile mode of the step")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, compile {args.compile}")
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "ds", frames={"train": 200, "val": 30, "test": 20}, size=160)
        for name in args.presets:
            bench(name, root, args.tiny_steps if name == "tiny" else args.paper_steps, device, args.compile)


if __name__ == "__main__":
    main()

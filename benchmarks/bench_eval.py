"""Evaluation runtime: policy windows per second (oracle-state inference, batched) and SfM seconds per sequence.

Usage: ``python benchmarks/bench_eval.py [--dataset DIR] [--policy best.pt] [--steps 10] [--batch 64] [--no-sfm]``.
Without ``--dataset`` a small rendered dataset (tests/data/eval_synth) is made in a temporary folder; without
``--policy`` a randomly initialised ``tiny`` policy times the inference path (its errors are meaningless).
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def synthetic_dataset(out: Path, frames: int, size: int) -> Path:
    spec = importlib.util.spec_from_file_location("eval_synth", ROOT / "tests" / "data" / "eval_synth" / "synth.py")
    synth = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(synth)
    return synth.make_eval_dataset(out, frames=frames, size=size)


def random_tiny_policy(manifest: dict):
    from endotrain.config import preset
    from endotrain.data import Normaliser
    from endotrain.model import MotionPolicyNet
    from endotrain.policy import Policy

    cfg = preset("tiny")
    return Policy(MotionPolicyNet(cfg.model), Normaliser(manifest["stats"], cfg.train.normalisation), cfg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path)
    parser.add_argument("--policy", type=Path)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--no-sfm", action="store_true")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (0: torch's default; on a shared machine it oversubscribes the "
                             "cores, 5 against 72 windows/s at a load of 3-4)")
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    from endocal.dataset.contract import load_manifest
    from endotrain.eval.baselines.sfm import pycolmap_missing
    from endotrain.eval.evaluate import EvalConfig, evaluate, load_policy

    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset or synthetic_dataset(Path(tmp) / "ds", args.frames, args.size)
        manifest = load_manifest(dataset)
        policy = load_policy(args.policy) if args.policy else random_tiny_policy(manifest)
        label = str(args.policy) if args.policy else "random tiny policy"
        cfg = EvalConfig(steps=args.steps, batch=args.batch)
        tic = time.perf_counter()
        result = evaluate(dataset, cfg, predictors={"Policy": policy})
        total = time.perf_counter() - tic
        m = result.methods[0]
        windows = len(m.windows()["start"])
        infer = sum(m.runtime_s.values())
        print(f"policy ({label}, {args.steps} DDIM steps, batch {args.batch}): {windows} windows in {infer:.2f} s "
              f"= {windows / infer:.1f} windows/s; whole evaluation incl. sanity rows and I/O {total:.2f} s")
        if args.no_sfm:
            return
        missing = pycolmap_missing()
        if missing:
            print(missing)
            return
        result = evaluate(dataset, cfg, baselines=["sfm-sift"], workdir=Path(tmp) / "work")
        sfm = next(r for r in result.methods if r.kind == "sfm")
        per_seq = ", ".join(f"{s}: {t:.1f} s" for s, t in sfm.runtime_s.items())
        mean = sum(sfm.runtime_s.values()) / max(len(sfm.runtime_s), 1)
        print(f"SfM (SIFT, GLOMAP global mapping, CPU): {mean:.1f} s per sequence ({per_seq}); "
              f"coverage {sfm.coverage_pct():.1f}%")


if __name__ == "__main__":
    main()

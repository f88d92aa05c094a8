"""Per-sequence clock check (``endocal.clock``) against the simulator's truth: error and CPU per sequence.

Run: ``python benchmarks/bench_clock.py [--seeds 0-2] [--scratch /tmp/bench_clock] [--demo /tmp/demo{seed}]
[--frames 240]``.

Two kinds of session, each over the seeds:

- ``short``: the test's session (``tiny`` preset, 8-s sequences of 240 frames, 160 px, noise on) with S02's clock
  shifted by 40 ms (``clock_shifts``), simulated and built once into ``--scratch`` with the true calibration and
  reused on later runs; ``--frames`` makes its sequences longer (1800: a minute);
- ``ideal``: the ``short`` sessions' tracker logs against ideal images: feature tracks synthesised from the true
  camera poses (the pairs ``endocal.clock.shard_tracks`` would track, 50 points a pair at 2-8 mm, 0.3 px noise), so
  that what is left is the error the tracker's noise alone leaves to the estimator;
- ``demo``: an existing ``endo demo`` folder per seed (``--demo``, ``{seed}`` replaced; 32 sequences of 3-4 s),
  read only: its dataset's shards, its session's tracker logs and its own handeye.json; its S02_L_pre is checked
  once more with its tracker log's clock moved by 40 ms (``demo+40``). Skipped when the folder is missing.

Per sequence it prints the estimate's error against the truth, its reported standard error, whether build-dataset
would warn about it (``endocal.dataset.build.clock_disagrees`` against the offset it is built with) and the CPU
seconds of ``check_sequence_clock``; then per kind the median and worst |error|, how many were within 3 ms, how many
were warned about and the CPU per frame of the 160 px shards.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from bench_handeye_seeds import parse_seeds  # the script's folder is on sys.path

if TYPE_CHECKING:
    from endocal.clock import PairTracks

SHIFT_S = 0.04
SHIFTED = "S02_L_pre"
Row = tuple[str, float, float, bool, float, int]  # sequence, error (s), std (s), warned, CPU (s), frames


def short_session(folder: Path, seed: int, frames: int = 240) -> Path:
    """The test's session with S02's clock shifted, ``frames`` a sequence, built with the true calibration (made
    once)."""
    from endocal.artifacts import header, write_json
    from endocal.dataset.build import BuildConfig, build_dataset
    from endocal.sim.presets import PRESETS
    from endocal.sim.session import load_truth, simulate_session

    if (folder / "ds" / "manifest.json").is_file():
        return folder
    preset = dataclasses.replace(PRESETS["tiny"], frames=(frames, frames), image_size=160, calib_duration_s=1.5)
    session = simulate_session(folder / "session", preset, seed=seed, clock_shifts={SHIFTED: SHIFT_S})
    truth = load_truth(folder / "session")
    doc = header("endo.handeye", 1)
    doc.update({"T_marker_camera": truth["T_marker_camera"], "time_offset_s": truth["time_offset_s"]})
    write_json(folder / "handeye.json", doc)
    truth["camera"].save(folder / "camera.json")
    build_dataset(session, folder / "camera.json", folder / "handeye.json", folder / "ds",
                  BuildConfig(clock_check=False))
    return folder


def ideal_tracks(frame_times: np.ndarray, T_tracker_camera: np.ndarray, K: np.ndarray,
                 rng: np.random.Generator) -> PairTracks:
    """``PairTracks`` of ideal images: the frame pairs ``shard_tracks`` uses, 50 points a pair seen by the true
    camera poses at 2-8 mm (a cavity wall), 0.3 px of noise on the second image."""
    from endocal import geometry
    from endocal.clock import PAIR_STEPS_S, PairTracks

    frame_s = float(np.median(np.diff(frame_times)))
    steps = sorted({max(1, int(round(s / frame_s))) for s in PAIR_STEPS_S})
    first = np.array([i for i in range(0, frame_times.size, 2) for s in steps if i + s < frame_times.size])
    second = np.array([i + s for i in range(0, frame_times.size, 2) for s in steps if i + s < frame_times.size])
    keep = np.isfinite(T_tracker_camera[first]).all((1, 2)) & np.isfinite(T_tracker_camera[second]).all((1, 2))
    first, second = first[keep], second[keep]
    T_b_a = geometry.relative(T_tracker_camera[second], T_tracker_camera[first])
    ray = np.concatenate([rng.uniform(-0.7, 0.7, (first.size, 50, 2)), np.ones((first.size, 50, 1))], -1)
    in_b = np.einsum("pij,pnj->pni", T_b_a[:, :3, :3], ray * rng.uniform(2, 8, (first.size, 50, 1)))
    in_b += T_b_a[:, None, :3, 3]
    x_b = in_b / in_b[..., 2:]
    x_b[..., :2] += rng.normal(0, 0.3 / K[0, 0], x_b[..., :2].shape)
    return PairTracks(first, second, ray, x_b, np.ones(x_b.shape[:2], bool))


def check_folder(folder: Path, dataset: str, extra_shift: str | None = None, ideal: bool = False) -> list[Row]:
    """The clock check of every sequence of a built folder (``session/``, ``dataset/`` or ``ds/``,
    ``handeye.json``); with ``extra_shift`` only that sequence, its tracker clock moved by ``SHIFT_S``; with
    ``ideal`` on ``ideal_tracks`` instead of its shard's images."""
    import h5py

    from endocal.camera import CameraModel, undistort_maps
    from endocal.clock import SMOOTH_S, ClockEstimate, check_sequence_clock, estimate_offset
    from endocal.dataset.build import check_sequence, clock_disagrees, time_offset_of
    from endocal.dataset.session import load_session
    from endocal.handeye import HandEyeResult
    from endocal.sim.session import load_truth
    from endocal.sync import smooth_stream

    manifest = json.loads((folder / dataset / "manifest.json").read_text())
    camera, handeye = CameraModel.load(folder / "camera.json"), HandEyeResult.load(folder / "handeye.json")
    K = undistort_maps(camera, manifest["config"]["size"]).K_out
    smooth_s, max_gap_s = manifest["config"]["smooth_s"], manifest["config"]["max_gap_s"]
    truth = load_truth(folder / "session")
    shards = {s["sequence"]: folder / dataset / s["path"] for s in manifest["shards"]}
    rows = []
    rng = np.random.default_rng(0)
    for entry in load_session(folder / "session" / "session.toml").sequences:
        if entry.id not in shards or (extra_shift and entry.id != extra_shift):
            continue
        stream = check_sequence(entry, camera, handeye, max_gap_s, smooth_s)[1]
        true_offset = truth["sequences"][entry.id]["time_offset_s"]
        if extra_shift:
            stream = dataclasses.replace(stream, times=stream.times + SHIFT_S)
            true_offset += SHIFT_S
        with h5py.File(shards[entry.id], "r") as f:
            frames = int(f["time"].shape[0])
        built_with = time_offset_of(entry, handeye)
        cpu = time.process_time()
        if ideal:
            seq = truth["sequences"][entry.id]
            times = np.asarray(seq["frame_times_s"])
            tracks = ideal_tracks(times, np.asarray(seq["T_tracker_camera"]), K, rng)
            clock = estimate_offset(tracks, times, smooth_stream(stream, SMOOTH_S, max_gap_s),
                                    handeye.T_marker_camera, K, built_with, max_gap_s=max_gap_s)
        else:
            clock = check_sequence_clock(shards[entry.id], stream, handeye.T_marker_camera, K, built_with, max_gap_s)
        cpu = time.process_time() - cpu
        measured = isinstance(clock, ClockEstimate)
        error, std = (clock.offset_s - true_offset, clock.std_s) if measured else (np.nan, np.nan)
        warned = measured and clock_disagrees(clock, built_with)
        rows.append((entry.id, error, std, warned, cpu, frames))
    return rows


def summary(name: str, rows: list[Row]) -> None:
    """One line per kind: how many were estimated, |error| median / worst, within 3 ms, warned, CPU per frame."""
    errors = np.abs([r[1] for r in rows]) * 1e3
    found = errors[np.isfinite(errors)]
    cpu, frames = sum(r[4] for r in rows), sum(r[5] for r in rows)
    figures = (f"median {np.median(found):.1f} ms, worst {found.max():.1f} ms, within 3 ms "
               f"{np.count_nonzero(found <= 3)}") if found.size else "none"
    print(f"{name:>9}: {found.size}/{len(rows)} estimated; |error| {figures}; warned {sum(r[3] for r in rows)}; "
          f"CPU {1e3 * cpu / frames:.2f} ms/frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--scratch", default="/tmp/bench_clock")
    parser.add_argument("--demo", default="/tmp/demo{seed}")
    parser.add_argument("--kinds", default="short,ideal,demo")
    parser.add_argument("--frames", type=int, default=240, help="frames of each short sequence (30 fps)")
    args = parser.parse_args()
    kinds = args.kinds.split(",")
    results: dict[str, list[Row]] = {k: [] for k in ("short", "short+40", "ideal", "ideal+40", "demo", "demo+40")}
    for seed in parse_seeds(args.seeds):
        runs = []
        for kind in ("short", "ideal"):
            if kind in kinds:
                name = f"s{seed}" if args.frames == 240 else f"f{args.frames}_s{seed}"
                runs.append((kind, short_session(Path(args.scratch) / name, seed, args.frames), "ds", None))
        demo = Path(args.demo.format(seed=seed))
        if "demo" in kinds and (demo / "dataset" / "manifest.json").is_file():
            runs += [("demo", demo, "dataset", None), ("demo+40", demo, "dataset", SHIFTED)]
        for kind, folder, dataset, extra in runs:
            for row in check_folder(folder, dataset, extra, ideal=kind == "ideal"):
                key = f"{kind}+40" if kind in ("short", "ideal") and row[0] == SHIFTED else kind
                results[key].append(row)
                print(f"seed {seed} {key:>8} {row[0]:<12} error {1e3 * row[1]:+7.1f} ms  std {1e3 * row[2]:6.1f} ms"
                      f"  {'warned' if row[3] else '      '}  CPU {row[4]:.2f} s ({row[5]} frames)")
    for name, rows in results.items():
        if rows:
            summary(name, rows)


if __name__ == "__main__":
    main()

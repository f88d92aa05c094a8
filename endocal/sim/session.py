"""A whole synthetic recording session with exact ground truth (what ``endo simulate`` writes).

Layout (docs/artifacts.md): ``calibration/`` (checkerboard video, frame times, tracker log), ``sequences/<specimen>/``
(one video, frame-times sidecar and tracker log per sequence), ``session.toml`` (the manifest ``endo build-dataset``
reads), ``truth.json`` (camera, hand-eye, clock offset, board pose and every frame's true camera pose) and, with
``preview``, ``preview.png``. Everything is written into a temporary folder beside ``out_dir`` and renamed at the end,
so an interrupted run leaves nothing that looks finished.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from endocal.artifacts import header, write_json
from endocal.camera import CameraModel
from endocal.errors import EndoError
from endocal.pools import usable_cores
from endocal.sim.calibration import CAPTURE_EPOCH_S, random_hand_eye, random_placement, simulate_calibration
from endocal.sim.calibration import frame_count as calibration_frame_count
from endocal.sim.lens import lens_schedule
from endocal.sim.motion import bspline_curve, image_motion_px, sinus_motion
from endocal.sim.nasal import operated, sample_shape, voxelise_shape
from endocal.sim.presets import Preset, get_preset, make_camera
from endocal.sim.render import EndoscopeRenderer
from endocal.sim.scene import make_textures
from endocal.sim.tracker import TOOL_NAME, TRACKER_RATE_HZ, file_time, simulate_tracker, tracked_at
from endocal.textfile import cv_path
from endocal.writable import replacing_folder

TRUTH_SCHEMA = "endo.truth"
TRUTH_SCHEMA_VERSION = 1
SESSION_FILES = ("session.toml", "truth.json")  # an earlier session holds them: --force replaces only such
ProgressFn = Callable[[str, int, int], None]
_THUMB = 128


def _toml_str(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def session_toml(name: str, preset: Preset, split: dict[str, list[str]], sequences: list[dict[str, str]]) -> str:
    """The ``session.toml`` manifest text (paths relative to its folder; schema in docs/artifacts.md)."""
    lines = [
        "schema_version = 1",
        f"name = {_toml_str(name)}",
        "",
        "[calibration]",
        'video = "calibration/calib.mp4"',
        'frame_times = "calibration/calib.frames.csv"',
        'tracker = "calibration/tracker.csv"',
        f"tool = {_toml_str(TOOL_NAME)}",
        f'board = "{preset.board.cols}x{preset.board.rows}"',
        f"square_mm = {preset.board.square_mm}",
        "",
        "[split]",
    ]
    for part in ("train", "val", "test"):
        lines.append(f"{part} = [{', '.join(_toml_str(s) for s in split[part])}]")
    for seq in sequences:
        lines += ["", "[[sequence]]"] + [f"{key} = {_toml_str(value)}" for key, value in seq.items()]
    return "\n".join(lines) + "\n"


def _contact_sheet(thumbs: list[tuple[str, np.ndarray]], columns: int = 6) -> np.ndarray:
    """A grid of labelled thumbnails (BGR)."""
    import cv2

    rows = -(-len(thumbs) // columns)
    sheet = np.zeros((rows * (_THUMB + 16), columns * _THUMB, 3), np.uint8)
    for k, (label, image) in enumerate(thumbs):
        r, c = divmod(k, columns)
        y, x = r * (_THUMB + 16), c * _THUMB
        sheet[y + 16:y + 16 + _THUMB, x:x + _THUMB] = cv2.resize(image, (_THUMB, _THUMB), interpolation=cv2.INTER_AREA)
        cv2.putText(sheet, label, (x + 2, y + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return sheet


def simulate_sequence(video_path: Path, tracker_path: Path, scene_rng: np.random.Generator, scene: Any,
                      camera: CameraModel, renderer: EndoscopeRenderer, T_tracker_world: np.ndarray,
                      T_marker_camera: np.ndarray, time_offset_s: float, capture_start_s: float, n_frames: int,
                      fps: float, noise: bool, dropout_interval_s: float,
                      progress: Callable[[int], None] | None = None, challenge: bool = False) -> dict[str, Any]:
    """Render one endoscopy sequence through ``scene`` and log its tracker; returns the sequence's truth.

    A ``challenge`` sequence moves in fast bursts and carries a fluid film and washouts on the lens
    (``endocal.sim.lens``); ordinary ones have them rarely.

    Truth: ``frame_times_s`` (capture clock), ``T_tracker_camera`` (N, 4, 4), ``tracked`` (N,), ``rich_fraction``
    (N,) the share of FOV pixels that see rich texture, ``T_tracker_world`` (the specimen's pose in tracker space).
    """
    from endocal.tracking.ndi_track import write_ndi_track_csv
    from endocal.video import write_video

    rng_motion, rng_tracker, rng_render, rng_light = (np.random.default_rng(s) for s in
                                                      np.random.SeedSequence(scene_rng.integers(2**63)).spawn(4))
    duration = (n_frames - 1) / fps
    motion = sinus_motion(rng_motion, scene, duration, bursts=0.3 if challenge else 0.05)
    lens = lens_schedule(rng_light, n_frames, fps, camera.width, challenge)
    rel = np.arange(n_frames) / fps
    if noise:
        rel = rel + rng_render.normal(0.0, 5e-4, n_frames)
    frame_times = file_time(capture_start_s + rel, 9)
    rel = frame_times - capture_start_s
    # Lamp power drifts slowly and sometimes dips (the surgeon's light source, fluid on the lens).
    light = bspline_curve(np.exp(rng_light.normal(0.0, 0.45, max(4, int(duration / 0.8)))), duration)

    def pose(capture_times: np.ndarray) -> np.ndarray:
        return T_tracker_world @ motion.pose(np.asarray(capture_times) - capture_start_s)

    T_world_camera = motion.pose(rel)
    stream = simulate_tracker(pose, frame_times[0], frame_times[-1], T_marker_camera, time_offset_s, rng_tracker,
                              noise, dropout_interval_s=dropout_interval_s)
    rich_fraction = np.zeros(n_frames)
    exposure_s = 0.6 / fps
    state = {"depth": 10.0}
    thumbs: list[np.ndarray] = []

    def frames():
        for i in range(n_frames):
            before, after = motion.pose(np.array([rel[i] - exposure_s / 2, rel[i] + exposure_s / 2]))
            blur = image_motion_px(camera.K, before, after, state["depth"])
            frame = renderer.render(scene, T_world_camera[i], rng_render, light=float(light(np.clip(rel[i], 0,
                                    duration))), noise=noise, blur_px=blur, lens=lens[i])
            inside = renderer.in_fov
            rich_fraction[i] = float(np.mean(frame.rich_label[inside]))
            state["depth"] = float(np.median(frame.depth[inside]))
            # start, mid, end: one frame is more than one of them in a sequence of one or two frames
            thumbs.extend([frame.image] * (0, n_frames // 2, n_frames - 1).count(i))
            if progress is not None:
                progress(i + 1)
            yield frame.image

    write_video(video_path, frames(), fps, frame_times)
    write_ndi_track_csv(tracker_path, [stream], with_time=True)
    return {
        "frame_times_s": frame_times,
        "T_tracker_camera": T_tracker_world @ T_world_camera,
        "tracked": tracked_at(stream, frame_times + time_offset_s),
        "rich_fraction": rich_fraction,
        "T_tracker_world": T_tracker_world,
        "challenge": challenge,
        "thumbnails": thumbs,
    }


def simulate_session(out_dir: str | os.PathLike, preset: str | Preset = "demo", seed: int = 0, noise: bool = True,
                     force: bool = False, progress: ProgressFn | None = None, preview: bool = False,
                     workers: int | None = None, clock_shifts: dict[str, float] | None = None) -> Path:
    """Write a complete synthetic session into ``out_dir`` and return the path of its ``session.toml``.

    ``preset`` is ``tiny`` (tests: seconds), ``demo`` (the README's demo: 16 specimens x 2 sequences, < 3 min on two
    cores) or ``bench``. ``noise=False`` turns off tracker noise, timestamp jitter and sensor noise (dropouts stay,
    they are part of the truth). ``progress(stage, done, total)`` is called as frames are rendered. Refuses a
    non-empty ``out_dir`` unless ``force``. ``workers`` processes render specimens in parallel (default: the
    preset's, capped by the CPU count); the result does not depend on it. Deterministic per machine for a seed.
    ``preset`` may also be a ``Preset`` itself (e.g. ``dataclasses.replace`` of one with longer sequences).
    ``clock_shifts`` maps sequence ids (``S02_L_pre``) to a change of that sequence's clock offset (s), as a
    restarted capture card makes: its tracker log is written with ``time_offset_s + shift`` (truth.json keeps each
    sequence's ``time_offset_s``).
    """
    config = preset if isinstance(preset, Preset) else get_preset(preset)
    ids = [_sequence_id(f"S{k + 1:02d}", side, phase) for k in range(config.specimens) for side, phase in
           config.sequences]
    unknown = sorted(set(clock_shifts or {}) - set(ids))
    if unknown:
        raise EndoError(f"clock_shifts names unknown sequences {', '.join(unknown)}; this preset has {', '.join(ids)}")
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise EndoError(f"seed must be a non-negative integer, got {seed!r}")
    out_dir = Path(out_dir)
    with replacing_folder(out_dir, force, SESSION_FILES) as tmp:
        n_workers = workers if workers is not None else min(config.workers, usable_cores())
        _write_session(tmp, config, int(seed), noise, progress, preview, max(1, int(n_workers)), clock_shifts or {})
    return out_dir / "session.toml"


@dataclass(frozen=True)
class _SpecimenJob:
    """Everything one worker needs to simulate one specimen's sequences (picklable)."""

    root: Path
    config: Preset
    specimen: str
    seed: np.random.SeedSequence
    texture_seed: np.random.SeedSequence
    camera: CameraModel
    T_marker_camera: np.ndarray
    time_offset_s: float
    capture_starts_s: tuple[float, ...]
    frame_counts: tuple[int, ...]
    noise: bool
    clock_shifts_s: tuple[float, ...]  # per sequence, added to time_offset_s
    challenge: tuple[bool, ...]


_TEXTURES: dict[tuple, Any] = {}


def _sequence_id(specimen: str, side: str, phase: str) -> str:
    """A simulated sequence's id: specimen, side initial, phase (``S01_L_pre``)."""
    return f"{specimen}_{side[0].upper()}_{phase}"


def _simulate_specimen(job: _SpecimenJob, progress: Callable[[str, int], None] | None = None) -> list[tuple]:
    """Render every sequence of one specimen; returns ``(manifest entry, truth, thumbnails)`` per sequence."""
    import cv2

    # Workers run side by side on few cores: one OpenCV thread each avoids oversubscription.
    cv2.setNumThreads(1)
    key = (job.texture_seed.entropy, job.texture_seed.spawn_key)
    if key not in _TEXTURES:
        _TEXTURES.clear()
        _TEXTURES[key] = make_textures(np.random.default_rng(job.texture_seed))
    config = job.config
    spec_rng = np.random.default_rng(job.seed)
    T_tracker_world = random_placement(spec_rng)
    renderer = EndoscopeRenderer(job.camera)
    shapes: dict[str, Any] = {}
    scenes: dict[tuple[str, str], Any] = {}
    results = []
    for (side, phase), start, n_frames, shift, challenge in zip(config.sequences, job.capture_starts_s,
                                                                job.frame_counts, job.clock_shifts_s, job.challenge,
                                                                strict=True):
        if side not in shapes:
            shapes[side] = sample_shape(spec_rng, config.scene_length_mm)
        if (side, phase) not in scenes:
            scenes[side, phase] = voxelise_shape(spec_rng, operated(shapes[side], spec_rng, phase), side,
                                                 textures=_TEXTURES[key])
        seq_id = _sequence_id(job.specimen, side, phase)
        folder = job.root / "sequences" / job.specimen
        folder.mkdir(parents=True, exist_ok=True)
        renderer.exposure = None
        truth = simulate_sequence(folder / f"{seq_id}.mp4", folder / f"{seq_id}_tracker.csv", spec_rng,
                                  scenes[side, phase], job.camera, renderer, T_tracker_world, job.T_marker_camera,
                                  job.time_offset_s + shift, start,
                                  n_frames, config.fps, job.noise, config.dropout_interval_s,
                                  progress=None if progress is None else (lambda k, s=seq_id: progress(s, k)),
                                  challenge=challenge)
        thumbs = truth.pop("thumbnails")
        entry = {
            "id": seq_id, "specimen": job.specimen,
            "video": f"sequences/{job.specimen}/{seq_id}.mp4",
            "frame_times": f"sequences/{job.specimen}/{seq_id}.frames.csv",
            "tracker": f"sequences/{job.specimen}/{seq_id}_tracker.csv",
            "tool": TOOL_NAME, "reference_tool": "", "side": side, "phase": phase,
        }
        results.append((entry, dict(truth, specimen=job.specimen, side=side, phase=phase,
                                    time_offset_s=job.time_offset_s + shift), thumbs))
    return results


@dataclass
class _SessionPlan:
    """The session-wide truth drawn before anything renders, and one job per specimen."""

    camera: CameraModel
    T_marker_camera: np.ndarray
    time_offset_s: float
    T_tracker_board: np.ndarray
    calib_start: float
    calib_seed: np.random.SeedSequence
    specimens: list[str]
    jobs: list[_SpecimenJob]
    total_frames: int
    clock_shifts: dict[str, float]  # sequence id -> change of its clock offset (s)


def _plan_session(root: Path, config: Preset, seed: int, noise: bool, clock_shifts: dict[str, float]) -> _SessionPlan:
    """Draw the camera, hand-eye, clock offset, board placement and every recording's start and length."""
    seeds = np.random.SeedSequence(seed)
    session_seed, calib_seed, texture_seed, *specimen_seeds = seeds.spawn(3 + config.specimens)
    rng = np.random.default_rng(session_seed)
    camera, T_marker_camera, time_offset_s, T_tracker_board, calib_start = _session_rig(config, rng)
    frame_counts = rng.integers(config.frames[0], config.frames[1] + 1, (config.specimens, len(config.sequences)))
    # Recordings follow each other on the capture clock, with pauses between them.
    clock = calib_start + config.calib_duration_s + float(rng.uniform(30, 90))
    starts = np.zeros(frame_counts.shape)
    for k in range(config.specimens):
        for j in range(len(config.sequences)):
            starts[k, j] = clock
            clock += frame_counts[k, j] / config.fps + float(rng.uniform(20, 120))
    specimens = [f"S{k + 1:02d}" for k in range(config.specimens)]
    # The last test specimen's first sequence is the challenge sequence of the test split.
    challenge = np.zeros(frame_counts.shape, bool)
    challenge[-1, 0] = config.challenge and config.split[2] > 0
    jobs = [_SpecimenJob(root, config, specimen, spec_seed, texture_seed, camera, T_marker_camera, time_offset_s,
                         tuple(starts[k].tolist()), tuple(int(n) for n in frame_counts[k]), noise,
                         tuple(clock_shifts.get(_sequence_id(specimen, *seq), 0.0) for seq in config.sequences),
                         tuple(bool(c) for c in challenge[k]))
            for k, (specimen, spec_seed) in enumerate(zip(specimens, specimen_seeds, strict=True))]
    n_calib = calibration_frame_count(config.calib_duration_s, config.fps)
    return _SessionPlan(camera, T_marker_camera, time_offset_s, T_tracker_board, calib_start, calib_seed, specimens,
                        jobs, n_calib + int(frame_counts.sum()), clock_shifts)


def _render(root: Path, config: Preset, plan: _SessionPlan, noise: bool, progress: ProgressFn | None,
            workers: int) -> tuple[dict[str, Any], list[list[tuple]]]:
    """Render the calibration video and every specimen (in ``workers`` processes): calibration truth and, per
    specimen, ``(manifest entry, truth, thumbnails)`` per sequence."""
    from concurrent.futures import ProcessPoolExecutor

    from endocal.pools import stop_pool, worker_context

    done = {"calibration": 0}

    def report(stage: str, k: int) -> None:
        done[stage] = k
        if progress is not None:
            progress(stage, sum(done.values()), plan.total_frames)

    def calibrate() -> dict[str, Any]:
        return simulate_calibration(root / "calibration", plan.camera, plan.T_marker_camera, plan.time_offset_s,
                                    config.board, seed=plan.calib_seed, noise=noise,
                                    duration_s=config.calib_duration_s, fps=config.fps,
                                    T_tracker_board=plan.T_tracker_board, capture_start_s=plan.calib_start,
                                    sweep=config.calib_sweep, progress=lambda _stage, k, _n: report("calibration", k))

    if workers <= 1:
        calib = calibrate()
        return calib, [_simulate_specimen(job, report) for job in plan.jobs]
    # Specimens render in worker processes while this one renders the calibration video.
    context = worker_context(["endocal.sim.session", "cv2"])
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        try:
            futures = [pool.submit(_simulate_specimen, job) for job in plan.jobs]
            calib = calibrate()
            per_specimen = []
            for future in futures:
                per_specimen.append(future.result())
                for entry, truth, _ in per_specimen[-1]:
                    report(entry["id"], len(truth["frame_times_s"]))
        except BaseException:
            stop_pool(pool)  # Ctrl-C or SIGTERM: not the rest of the specimens first
            raise
    return calib, per_specimen


def _write_manifests(root: Path, config: Preset, seed: int, noise: bool, plan: _SessionPlan,
                     calib: dict[str, Any], per_specimen: list[list[tuple]]) -> list[tuple[str, np.ndarray]]:
    """Write session.toml and truth.json; returns the sequences' thumbnails for the preview."""
    entries: list[dict[str, str]] = []
    truth_sequences: dict[str, Any] = {}
    thumbs: list[tuple[str, np.ndarray]] = []
    for results in per_specimen:
        for entry, truth, images in results:
            entries.append(entry)
            truth_sequences[entry["id"]] = truth
            thumbs += [(f"{entry['id']} {n}", im) for n, im in zip(("start", "mid", "end"), images, strict=True)]
    n_train, n_val, _ = config.split
    specimens = plan.specimens
    split = {"train": specimens[:n_train], "val": specimens[n_train:n_train + n_val],
             "test": specimens[n_train + n_val:]}
    (root / "session.toml").write_text(session_toml(f"sim-{config.name}-{seed}", config, split, entries))
    # The preset's settings too: a dataclasses.replace'd preset keeps the name it was made from.
    settings = {**dataclasses.asdict(config), "board": config.board.to_dict()}
    doc = header(TRUTH_SCHEMA, TRUTH_SCHEMA_VERSION, {"preset": config.name, "preset_settings": settings,
                                                      "seed": seed, "noise": noise, "clock_shifts": plan.clock_shifts})
    doc.update({
        "camera": plan.camera.to_dict(),
        "T_marker_camera": plan.T_marker_camera,
        "time_offset_s": plan.time_offset_s,
        "T_tracker_board": plan.T_tracker_board,
        "board": config.board.to_dict(),
        "tool": TOOL_NAME,
        "tracker_rate_hz": TRACKER_RATE_HZ,
        "fps": config.fps,
        "split": split,
        "sequences": truth_sequences,
        "calibration": {key: calib[key] for key in ("frame_times_s", "T_tracker_camera", "T_board_camera",
                                                    "tracked")},
    })
    write_json(root / "truth.json", doc)
    return thumbs


def _write_preview(root: Path, thumbs: list[tuple[str, np.ndarray]]) -> None:
    import cv2

    cap = cv2.VideoCapture(cv_path(root / "calibration" / "calib.mp4", "video"))
    ok, first = cap.read()
    cap.release()
    sheet = _contact_sheet(([("calibration", first)] if ok else []) + thumbs)
    if not cv2.imwrite(cv_path(root / "preview.png", "preview"), sheet):
        raise EndoError(f"cannot write {root / 'preview.png'}; check the folder is writable")


def _write_session(root: Path, config: Preset, seed: int, noise: bool, progress: ProgressFn | None,
                   preview: bool, workers: int, clock_shifts: dict[str, float]) -> None:
    plan = _plan_session(root, config, seed, noise, clock_shifts)
    calib, per_specimen = _render(root, config, plan, noise, progress, workers)
    thumbs = _write_manifests(root, config, seed, noise, plan, calib, per_specimen)
    if preview:
        _write_preview(root, thumbs)


def _session_rig(config: Preset, rng: np.random.Generator) -> tuple[CameraModel, np.ndarray, float, np.ndarray,
                                                                     float]:
    """A session's camera, ``T_marker_camera``, clock offset, board placement and calibration start, drawn in order."""
    camera = make_camera(config.lens, config.image_size, rng)
    T_marker_camera = random_hand_eye(rng)
    time_offset_s = float(rng.uniform(-0.2, 0.2))
    T_tracker_board = random_placement(rng)
    calib_start = CAPTURE_EPOCH_S + float(rng.uniform(0, 1e7))
    return camera, T_marker_camera, time_offset_s, T_tracker_board, calib_start


def simulate_session_calibration(out_dir: str | os.PathLike, preset: str | Preset = "demo", seed: int = 0,
                                 noise: bool = True) -> dict[str, Any]:
    """Only the calibration recording of ``simulate_session(preset=preset, seed=seed)``, identical to the one a
    whole session writes (same camera, hand-eye, offset, board pose and frames), into ``out_dir``; returns its truth
    (``endocal.sim.calibration.simulate_calibration``). For studies of calibration alone, without the sequences."""
    config = preset if isinstance(preset, Preset) else get_preset(preset)
    session_seed, calib_seed = np.random.SeedSequence(int(seed)).spawn(2)
    camera, T_marker_camera, time_offset_s, T_tracker_board, calib_start = _session_rig(
        config, np.random.default_rng(session_seed))
    return simulate_calibration(out_dir, camera, T_marker_camera, time_offset_s, config.board, seed=calib_seed,
                                noise=noise, duration_s=config.calib_duration_s, fps=config.fps,
                                T_tracker_board=T_tracker_board, capture_start_s=calib_start,
                                sweep=config.calib_sweep)


def load_truth(session_dir: str | os.PathLike) -> dict[str, Any]:
    """Read a session's ``truth.json`` with arrays back as numpy (poses (N, 4, 4), flags bool)."""
    from endocal.artifacts import read_json

    doc = read_json(Path(session_dir) / "truth.json", TRUTH_SCHEMA, TRUTH_SCHEMA_VERSION)
    for key in ("T_marker_camera", "T_tracker_board"):
        doc[key] = np.asarray(doc[key], dtype=np.float64)
    doc["camera"] = CameraModel.from_dict(doc["camera"])
    parts = list(doc["sequences"].values()) + [doc["calibration"]]
    for part in parts:
        for key, value in part.items():
            if key.startswith("T_") or key in ("frame_times_s", "rich_fraction"):
                part[key] = np.asarray(value, dtype=np.float64)
            elif key == "tracked":
                part[key] = np.asarray(value, dtype=bool)
    return doc


def challenge_sequence(session_dir: str | os.PathLike) -> str | None:
    """The id of a simulated session's challenge sequence (``truth.json``), or None when it has none."""
    sequences = load_truth(session_dir)["sequences"]
    return next((seq_id for seq_id, part in sequences.items() if part.get("challenge")), None)

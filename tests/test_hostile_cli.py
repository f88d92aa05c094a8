"""Hostile input to the ``endo`` commands (issue 14, items 9, 14-19, 21): one plain line, a non-zero exit, no
traceback, no segfault, nothing half-written.

Sessions are the hand-made ones of ``test_dataset`` (mp4 + sidecar + NDI Track CSV with known poses), damaged one
way per test. Commands run in this process through Typer's test runner (an exception escaping the command would
show in ``result.exception``), or in a subprocess where the failure was a crash or needs a signal.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_dataset import make_session, write_camera
from typer.testing import CliRunner

from cli.main import app
from endocal.errors import EndoError

REPO = Path(__file__).resolve().parents[1]
READ_ONLY = Path("/sys/endo-hostile-test")  # not writable even for root


def run(args: list[str]):
    result = CliRunner().invoke(app, [str(a) for a in args])
    escaped = result.exception if not isinstance(result.exception, SystemExit) else None
    assert escaped is None, f"exception escaped the command: {escaped!r}"
    return result


def one_line_error(result, code: int | None = None) -> str:
    """The command failed with one line on stderr and no traceback; returns that line."""
    assert result.exit_code != 0
    if code is not None:
        assert result.exit_code == code, result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    return lines[0]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    path, _ = make_session(root / "src")
    return path


def build_args(session: Path, out: Path, *extra: str) -> list:
    return ["build-dataset", session, "--camera", session.parent / "camera.json", "--handeye",
            session.parent / "handeye.json", "--out", out, *extra]


# ---- 19: user text and help texts print as plain text -----------------------------------------------------------


def test_square_brackets_in_user_text_print_literally(session):
    src = session.parent
    result = run(["calib", "handeye", src / "S02_L_pre.mp4", "--tracker", src / "S02_L_pre_tracker.csv",
                  "--camera", src / "camera.json", "--tool", "[/bold]", "--frame-times", src / "S02_L_pre.frames.csv",
                  "--board", "9x6", "--square", "2.5", "--out", src.parent / "he" / "handeye.json"])
    line = one_line_error(result, 2)
    assert "'[/bold]'" in line and "Endoscope" in line


def test_help_texts_keep_square_brackets():
    result = run(["eval", "--help"])
    assert result.exit_code == 0
    assert "endo[baselines]" in " ".join(result.stdout.split())


# ---- 16: output folder writable, checked before any work ---------------------------------------------------------


@pytest.fixture
def no_work(monkeypatch):
    """Every command's main work fails the test if it starts."""

    def started(*args, **kwargs):
        raise AssertionError("the work started before the output folder was checked")

    import endocal.dataset.build
    import endocal.intrinsics
    import endocal.sim.session
    import endotrain.eval.evaluate
    import endotrain.train

    monkeypatch.setattr(endocal.intrinsics, "calibrate_recording", started)
    monkeypatch.setattr(endocal.dataset.build, "build_dataset", started)
    monkeypatch.setattr(endocal.sim.session, "simulate_session", started)
    monkeypatch.setattr(endotrain.train, "train", started)
    monkeypatch.setattr(endotrain.eval.evaluate, "evaluate", started)


@pytest.mark.parametrize("command", ["intrinsics", "handeye", "build", "train", "eval", "simulate", "sheet"])
def test_read_only_output_is_refused_before_the_work(command, session, tmp_path, no_work):
    if os.access("/sys", os.W_OK) and not READ_ONLY.parent.is_dir():
        pytest.skip("no read-only folder on this machine")
    src = session.parent
    args = {
        "intrinsics": ["calib", "intrinsics", src / "S01_L_pre.mp4", "--square", "2.5", "--out",
                       READ_ONLY / "camera.json"],
        "handeye": ["calib", "handeye", "--marker-poses", src / "camera.json", "--board-poses", src / "camera.json",
                    "--out", READ_ONLY / "handeye.json"],
        "build": build_args(session, READ_ONLY),
        "train": ["train", tmp_path / "dataset", "--out", READ_ONLY / "run", "--preset", "tiny"],
        "eval": ["eval", tmp_path / "dataset", "--out", READ_ONLY / "report"],
        "simulate": ["simulate", "--out", READ_ONLY / "session", "--preset", "tiny"],
        "sheet": ["dataset", "info", tmp_path / "dataset", "--contact-sheet", READ_ONLY / "sheet.png"],
    }[command]
    line = one_line_error(run(args))
    assert "cannot write" in line and str(READ_ONLY) in line


def test_disk_full_during_build_is_one_line_and_leaves_no_shard(session, tmp_path, monkeypatch):
    from endocal.dataset import shard

    def full(self, image):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.path))

    monkeypatch.setattr(shard.ShardWriter, "append", full)
    out = tmp_path / "dataset"
    line = one_line_error(run(build_args(session, out)))
    assert "disk is full" in line
    assert not list(out.rglob("*.h5")) and not list(out.rglob("*.part")) and not (out / "manifest.json").exists()


def test_build_without_room_for_its_shards_is_refused_before_writing(session, tmp_path, monkeypatch):
    import shutil

    import endocal.writable
    from endocal.dataset.build import BuildConfig, build_dataset

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(endocal.writable.shutil, "disk_usage", lambda path: usage._replace(free=1 << 20))
    out = tmp_path / "dataset"
    with pytest.raises(EndoError, match=r"writing 4 shard\(s\) needs about \d+ MiB .* 1 MiB free"):
        build_dataset(session, session.parent / "camera.json", session.parent / "handeye.json", out, BuildConfig())
    assert not list(out.rglob("*.h5")) and not list(out.rglob("*.part"))


# ---- 15: a path OpenCV would crash on -----------------------------------------------------------------------------


def test_video_path_with_byte_0xff_is_refused_not_a_segfault(session, tmp_path):
    folder = os.fsencode(tmp_path) + b"/bad\xff"
    os.mkdir(folder)
    video = folder + b"/v.mp4"
    with open(video, "wb") as f:
        f.write((session.parent / "S02_L_pre.mp4").read_bytes())
    out = tmp_path / "camera.json"
    proc = subprocess.run([sys.executable, "-m", "cli.main", "calib", "intrinsics", video, "--square", "2.5",
                           "--out", os.fsencode(out)], cwd=REPO, capture_output=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    stderr = proc.stderr.decode("utf-8", "replace")
    assert proc.returncode == 2, stderr
    assert "not UTF-8" in stderr and "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_a_file_that_is_no_video_is_one_line_without_ffmpegs_own(tmp_path):
    # FFmpeg printed "moov atom not found" on stderr before endo's error, once per open attempt.
    video = tmp_path / "notes.mp4"
    video.write_text("not a video\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    proc = subprocess.run([sys.executable, "-m", "cli.main", "calib", "intrinsics", str(video), "--square", "2.5",
                           "--out", str(tmp_path / "camera.json")], cwd=REPO, capture_output=True, timeout=300,
                          env=dict(env, PYTHONPATH=str(REPO)))
    stderr = proc.stderr.decode("utf-8", "replace")
    assert proc.returncode == 2 and stderr.strip().splitlines() == [
        f"error: cannot open video {video} (not a video, or a codec OpenCV lacks); re-encode it as mp4"], stderr


# ---- 17: text that is not UTF-8, symlink loops --------------------------------------------------------------------


def test_latin1_session_toml_names_file_and_offset(session, tmp_path):
    bad = tmp_path / "session.toml"
    text = session.read_bytes()
    bad.write_bytes(text.replace(b'name = "handmade"', b'name = "hand\xe9made"'))
    line = one_line_error(run(build_args(bad, tmp_path / "out")), 2)
    offset = text.index(b'name = "handmade"') + len(b'name = "hand')
    assert str(bad) in line and "0xe9" in line and f"offset {offset}" in line


def test_latin1_pose_file_frame_times_and_tum_are_one_line(session, tmp_path):
    from endotrain.eval.baselines.trajectory_io import read_tum

    poses = tmp_path / "poses.txt"
    poses.write_bytes(b"# cam\xe9ra\n" + b"1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n")
    line = one_line_error(run(["calib", "handeye", "--marker-poses", poses, "--board-poses", poses, "--out",
                               tmp_path / "he.json"]), 2)
    assert str(poses) in line and "offset 5" in line
    for path, read in ((tmp_path / "times.csv", "frame_times"), (tmp_path / "traj.txt", "tum")):
        path.write_bytes(b"frame,time\n0,1.0\n" if read == "frame_times" else b"1.0 0 0 0 0 0 0 1\n")
        path.write_bytes(path.read_bytes() + b"# \xff\n")
        with pytest.raises(EndoError, match="offset"):
            (read_tum if read == "tum" else _read_frame_times)(path)


def _read_frame_times(path):
    from endocal.video import read_frame_times

    return read_frame_times(path)


def test_symlink_loop_in_a_session_path_is_one_line(session, tmp_path):
    root = tmp_path / "src"
    root.mkdir()
    for f in session.parent.iterdir():
        (root / f.name).symlink_to(f)
    (root / "loop.mp4").symlink_to(root / "loop.mp4")
    (root / "session.toml").unlink()
    (root / "session.toml").write_text(session.read_text().replace('video = "S03_L_pre.mp4"',
                                                                    'video = "loop.mp4"'))
    result = run(build_args(root / "session.toml", tmp_path / "out"))
    line = one_line_error(result)
    assert "loop" in line.lower()


# ---- 18: Ctrl-C ---------------------------------------------------------------------------------------------------


def test_interrupt_exits_130_saying_what_is_kept(session, tmp_path, monkeypatch):
    import endocal.dataset.build

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(endocal.dataset.build, "build_dataset", interrupted)
    result = run(build_args(session, tmp_path / "out"))
    assert one_line_error(result, 130) == "interrupted; finished shards are kept, rerun to continue"


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_or_sigterm_with_two_workers_prints_no_worker_traceback(tmp_path, signum, code):
    """Ctrl-C, or SIGTERM as a scheduler stops a job: one line, and no shard temporary left behind (SIGTERM
    killed the build with its temporaries before it was handled like Ctrl-C)."""
    specs = [{"id": f"S0{k}_L_pre", "specimen": f"S0{min(k, 3)}", "n": 240, "phase": float(k), "dropout": None}
             for k in (1, 2, 3, 4)]
    session, _ = make_session(tmp_path / "src", specs)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, build_args(session, out, "--workers", "2"))],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            env=dict(os.environ, PYTHONPATH=str(REPO)),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 240
    while not list(out.glob("shards/*/.*.part")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.skip("the build finished before a worker was seen running")
    os.killpg(proc.pid, signum)  # what a terminal does on Ctrl-C: the whole process group
    _, stderr = proc.communicate(timeout=120)
    text = stderr.decode()
    assert proc.returncode == code, text
    assert text.strip() == "interrupted; finished shards are kept, rerun to continue"
    assert not (out / "manifest.json").exists() and not list(out.glob("shards/*/.*.part"))


# ---- 9 and 14: tracker rows ----------------------------------------------------------------------------------------


NDI_HEADER = "#Tools,Tool,Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers"


def ndi_row(n: str, frame: int, t: float, q0: str = "1", tx: str = "10") -> str:
    return f"{n},Port 0x01: Endoscope s/n:1,{frame},{t},1,OK,{q0},0,0,0,{tx},20,-300,0.1,0"


def read_log(tmp_path: Path, rows: list[str]):
    from endocal.tracking import read_tracker

    path = tmp_path / "log.csv"
    path.write_text("\n".join([NDI_HEADER, *rows]) + "\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        stream = read_tracker(path, tool="Endoscope")["Endoscope"]
    return stream, [str(w.message) for w in caught]


@pytest.mark.parametrize("bad", [{"tx": "1e300"}, {"tx": "inf"}, {"q0": "1e200"}, {"tx": "3e4"}])
def test_impossible_tracker_values_are_missing_and_said_once(tmp_path, bad):
    rows = [ndi_row("1", k, 100 + k / 60) for k in range(10)]
    rows[3] = ndi_row("1", 3, 100 + 3 / 60, **bad)
    rows[6] = ndi_row("1", 6, 100 + 6 / 60, **bad)
    stream, said = read_log(tmp_path, rows)
    assert stream.ok.tolist() == [k not in (3, 6) for k in range(10)]
    assert np.all(np.abs(stream.T_tracker_tool[stream.ok, :3, 3]) < 1e3)
    assert len([m for m in said if "impossible" in m]) == 1 and "2 sample(s)" in said[0]


@pytest.mark.parametrize("count", ["nan", "inf", "-1", "1e300"])
def test_bad_ndi_tool_counts_are_skipped_with_a_warning(tmp_path, count):
    rows = [ndi_row("1", k, 100 + k / 60) for k in range(6)]
    rows[2] = ndi_row(count, 2, 100 + 2 / 60)
    stream, said = read_log(tmp_path, rows)
    assert len(stream) == 5 and 2 not in stream.frame.tolist() and any("tool count" in m for m in said)


def test_swapped_ndi_times_are_sorted_with_a_warning(tmp_path):
    rows = [ndi_row("1", k, 100 + k / 60) for k in range(6)]
    rows[2], rows[3] = rows[3], rows[2]
    stream, said = read_log(tmp_path, rows)
    assert np.all(np.diff(stream.times) > 0) and stream.frame.tolist() == list(range(6))
    assert any("backwards" in m for m in said)


def test_build_with_a_1e300_tracker_row_has_finite_poses_and_stats(session, tmp_path):
    root = tmp_path / "src"
    root.mkdir()
    for f in session.parent.iterdir():
        (root / f.name).write_bytes(f.read_bytes())
    log = root / "S01_R_post_tracker.csv"
    lines = log.read_text().splitlines()
    fields = lines[40].split(",")
    fields[10] = "1e300"  # Tx of the row's only tool block
    lines[40] = ",".join(fields)
    log.write_text("\n".join(lines) + "\n")
    result = run(build_args(root / "session.toml", tmp_path / "out"))
    assert result.exit_code == 0, result.stderr
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    stats = json.dumps(manifest["stats"])
    assert "Infinity" not in stats and "NaN" not in stats


@pytest.mark.parametrize("times", [[1.0, 1.1, 1.05], [1.0, 1.1, 1.1]])
def test_frame_times_that_repeat_or_go_back_are_refused(tmp_path, times):
    path = tmp_path / "v.frames.csv"
    path.write_text("frame,time\n" + "".join(f"{k},{t}\n" for k, t in enumerate(times)))
    with pytest.raises(EndoError, match=r"v.frames.csv:4: frame 2 .* repeat or go back"):
        _read_frame_times(path)


# ---- 21: misleading messages ---------------------------------------------------------------------------------------


def test_handeye_refuses_a_video_of_another_size_before_detecting(session, tmp_path, monkeypatch):
    import endocal.checkerboard

    def started(*args, **kwargs):
        raise AssertionError("corner detection started")

    monkeypatch.setattr(endocal.checkerboard, "detect_corners", started)
    src = session.parent
    small = write_camera(tmp_path / "camera_small.json", width=96, height=96)
    result = run(["calib", "handeye", src / "S02_L_pre.mp4", "--tracker", src / "S02_L_pre_tracker.csv",
                  "--camera", small, "--board", "9x6", "--square", "2.5", "--out", tmp_path / "handeye.json"])
    line = one_line_error(result, 2)
    assert "160x128" in line and "96x96" in line


@pytest.mark.parametrize("option", [["--square", "inf"], ["--square", "nan"], ["--max-views", "0"]])
def test_intrinsics_options_refused_up_front(session, tmp_path, monkeypatch, option):
    import endocal.checkerboard

    def started(*args, **kwargs):
        raise AssertionError("board detection started")

    monkeypatch.setattr(endocal.checkerboard, "detect_in_video", started)
    args = ["calib", "intrinsics", session.parent / "S02_L_pre.mp4", "--square", "2.5",
            "--out", tmp_path / "camera.json", *option]
    line = one_line_error(run(args), 2)
    assert ("square" if option[0] == "--square" else "--max-views") in line


def test_empty_tracker_log_is_called_empty(tmp_path):
    from endocal.tracking import read_tracker

    path = tmp_path / "ndi.csv"
    path.write_bytes(b"")
    with pytest.raises(EndoError, match="is empty"):
        read_tracker(path)


def test_frame_times_with_a_bom_are_read(tmp_path):
    path = tmp_path / "v.frames.csv"
    path.write_bytes(b"\xef\xbb\xbfframe,time\n0,1.0\n1,1.5\n")
    frames, times = _read_frame_times(path)
    assert frames.tolist() == [0, 1] and times.tolist() == [1.0, 1.5]


def test_manifest_input_paths_do_not_depend_on_the_working_folder(session, tmp_path, monkeypatch):
    monkeypatch.chdir(session.parent)
    result = run(["build-dataset", "session.toml", "--camera", "camera.json", "--handeye", "handeye.json",
                  "--out", tmp_path / "out"])
    assert result.exit_code == 0, result.stderr
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    paths = [v["path"] for v in manifest["inputs"].values()] + [manifest["handeye"]["path"]]
    assert all(Path(p).is_absolute() and Path(p).is_file() for p in paths)


def test_stale_simulate_part_folders_are_removed(tmp_path):
    from endocal.writable import remove_stale_parts

    out = tmp_path / "session"
    killed = tmp_path / ".session.x1y2z3.part"  # a killed simulate of an older endo (no process id in the name)
    dead = tmp_path / ".session.pid999999999.abcd.part"
    running = tmp_path / f".session.pid{os.getpid()}.efgh.part"
    other = tmp_path / ".other.pid999999999.ijkl.part"
    for folder in (killed, dead, running, other):
        (folder / "sequences").mkdir(parents=True)
    assert sorted(remove_stale_parts(out)) == sorted([killed, dead])
    assert running.is_dir() and other.is_dir() and not killed.exists() and not dead.exists()


@pytest.mark.parametrize("flag", [["--w", "0"], ["--w", "-3"]])
def test_view_refuses_a_window_below_one_frame(tmp_path, flag):
    result = run(["view", tmp_path, "--sequence", "S01_L_pre", "--out", tmp_path / "v.rrd", *flag])
    assert f"{flag[0]} {flag[1]} must be at least 1 frame" in one_line_error(result, 2)
    assert not (tmp_path / "v.rrd").exists()


@pytest.mark.parametrize(("command", "extra", "said"), [
    ("intrinsics", ["--fov", "10,10,-5"], "--fov '10,10,-5': the centre must be finite and the radius above 0 px"),
    ("intrinsics", ["--fov", "nan,1,2"], "--fov 'nan,1,2': the centre must be finite"),
    ("intrinsics", ["--every", "0"], "--every 0 must be at least 1"),
    ("intrinsics", ["--opencv-yaml", "{tmp}/out.json"], "is given for two outputs"),
    ("handeye", ["--offset-range", "nan"], "--offset-range nan must be above 0 and at most 60 s"),
    ("handeye", ["--offset-range", "-1"], "--offset-range -1.0 must be above 0"),
    ("handeye", ["--out", "{tmp}/camera.json"], "is an input of this command"),
    ("handeye", ["--out", "{tmp}/out.png"], "is given for two outputs"),
])
def test_calibration_flags_refused_before_any_work(tmp_path, command, extra, said):
    """Bad values and colliding outputs are one line before any frame is read, and nothing is written."""
    camera = tmp_path / "camera.json"
    camera.write_text("{}")
    args = {"intrinsics": ["calib", "intrinsics", tmp_path / "calib.mp4", "--square", "2.5"],
            "handeye": ["calib", "handeye", tmp_path / "calib.mp4", "--tracker", tmp_path / "calib.csv", "--camera",
                        camera]}[command]
    result = run([*args, "--out", tmp_path / "out.json", *(a.format(tmp=tmp_path) for a in extra)])
    assert said in one_line_error(result, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["camera.json"]


@pytest.fixture
def no_dataset_work(monkeypatch):
    """``endo dataset info`` fails the test if it starts reading the dataset."""
    import endocal.dataset.info

    def started(*args, **kwargs):
        raise AssertionError("the dataset was read before the contact sheet was checked")

    monkeypatch.setattr(endocal.dataset.info, "dataset_info", started)


@pytest.mark.parametrize("name", ["sheet.txt", "sheet"])
def test_contact_sheet_of_no_image_format_is_refused_before_the_work(tmp_path, no_dataset_work, name):
    """A .txt sheet was a cv2 traceback after the whole realism pass."""
    line = one_line_error(run(["dataset", "info", tmp_path / "dataset", "--contact-sheet", tmp_path / name]), 2)
    assert "is not an image format" in line and "name it .png, .jpg or .jpeg" in line
    assert not list(tmp_path.iterdir())


def test_existing_contact_sheet_is_kept_without_force(tmp_path, no_dataset_work):
    sheet = tmp_path / "sheet.png"
    sheet.write_bytes(b"mine")
    line = one_line_error(run(["dataset", "info", tmp_path / "dataset", "--contact-sheet", sheet]), 2)
    assert line.endswith(f"{sheet} exists; pass --force to overwrite it") and sheet.read_bytes() == b"mine"


def test_export_camera_never_overwrites_its_own_input(tmp_path):
    camera = write_camera(tmp_path / "cam.json")
    before = camera.read_bytes()
    line = one_line_error(run(["export", "camera", camera, "--to", "ros", "--out", camera, "--force"]), 2)
    assert "is an input of this command" in line and camera.read_bytes() == before


def test_several_existing_outputs_are_named_in_one_plural_line(tmp_path):
    poses = tmp_path / "poses.txt"
    poses.write_text("")
    out = tmp_path / "he.json"
    out.write_text("{}")
    out.with_suffix(".png").write_bytes(b"png")
    line = one_line_error(run(["calib", "handeye", "--marker-poses", poses, "--board-poses", poses, "--out", out]), 2)
    assert line.endswith(f"{out}, {out.with_suffix('.png')} exist; pass --force to overwrite them")


def test_an_interrupted_train_says_resume_only_when_it_has_a_checkpoint(tmp_path):
    """Interrupted before its first epoch ended, a run has no last.pt: --resume would refuse it, so the advice
    is --force; after an epoch, --resume."""
    from cli.train import _interrupted

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")
    assert "rerun with --force" in _interrupted({"out": run_dir}) and "--resume " not in _interrupted({"out": run_dir})
    (run_dir / "last.pt").write_bytes(b"")
    assert "rerun with --resume" in _interrupted({"out": run_dir})


def test_a_folder_or_a_binary_file_for_a_file_says_what_it_is(session, tmp_path):
    """The usual slips: the run folder for its best.pt, the session folder for its session.toml, a checkpoint for
    camera.json. They read as 'does not exist' or as a text file in the wrong encoding."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "best.pt").write_bytes(b"\x80\x02\x00\x00")
    result = run(["eval", str(tmp_path / "ds"), "--policy", str(run_dir), "--out", str(tmp_path / "e")])
    assert one_line_error(result, 2) == (f"error: {run_dir} is a folder (it holds best.pt); give the checkpoint "
                                         "file itself")
    result = run(build_args(session.parent, tmp_path / "out"))
    assert one_line_error(result, 2) == (f"error: {session.parent} is a folder (it holds session.toml); give the "
                                         "session manifest file itself")
    args = build_args(session, tmp_path / "out")
    args[args.index("--camera") + 1] = str(run_dir / "best.pt")
    assert f"{run_dir / 'best.pt'} is a binary file, not text" in run(args).output


def test_trajectories_that_name_no_sequence_are_refused(tmp_path):
    """A dataset given as --trajectories scored nothing and still wrote a report, exit 0."""
    from test_eval import synth

    dataset = synth.make_eval_dataset(tmp_path / "ds", frames=30, size=64)
    result = run(["eval", dataset, "--trajectories", dataset, "--out", tmp_path / "e"])
    assert "none names a sequence of split 'test'" in one_line_error(result, 2)
    assert not (tmp_path / "e").exists()


def test_permission_denied_is_said_once_and_fits_reading_too():
    """A manifest that may not be read said 'Permission denied; permission denied; choose a folder you may write'."""
    from cli.failures import describe_failure

    message, code = describe_failure(PermissionError(errno.EACCES, "Permission denied", "ds/manifest.json"))
    assert message == ("ds/manifest.json: Permission denied; fix its permissions (to read a file, or to write in a "
                       "folder), or choose another path") and code == 1


def test_resource_failures_are_one_line_naming_what_to_do():
    """Out of memory was a numpy or torch traceback; a file-size limit had no hint (seen with ulimit -v / -f)."""
    import numpy as np

    from cli.failures import describe_failure

    try:
        np.empty(1 << 62, np.uint8)
    except MemoryError as err:
        message, code = describe_failure(err)
    assert message.startswith("out of memory (Unable to allocate") and "smaller --batch" in message and code == 1
    torch_oom = RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: can't allocate memory:\n"
                             " you tried to allocate 1 bytes. Error code 12 (Cannot allocate memory)")
    message, code = describe_failure(torch_oom)
    assert message.startswith("out of memory ([enforce fail") and "\n" not in message and code == 1
    cuda_oom = RuntimeError("CUDA out of memory. Tried to allocate 20.00 GiB (GPU 0; 79.1 GiB total capacity)")
    assert describe_failure(cuda_oom)[0].startswith("out of memory (CUDA out of memory.")  # torch.OutOfMemoryError's
    assert describe_failure(RuntimeError("a bug")) is None
    message, _ = describe_failure(OSError(errno.EFBIG, "File too large", "run/best.pt"))
    assert message.startswith("run/best.pt: File too large;") and "ulimit -f" in message


def test_a_utf16_session_toml_says_utf16_not_binary(session, tmp_path):
    """PowerShell's `>` and Excel's "Unicode text" write UTF-16 with a byte-order mark: full of NUL bytes, but text."""
    utf16 = tmp_path / "session16.toml"
    utf16.write_bytes(session.read_text().encode("utf-16"))
    message = one_line_error(run(build_args(utf16, tmp_path / "out")), 2)
    assert "is UTF-16 text" in message and "save it as UTF-8" in message


def test_an_occupied_run_folder_offers_resume_only_with_a_checkpoint(tmp_path):
    """A folder with no last.pt was told to pass --resume, which then refused it."""
    from endotrain.train import check_run_dir

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(EndoError, match="holds no last.pt to resume; pass --force") as err:
        check_run_dir(tmp_path, resume=False, force=False)
    assert "--resume" not in str(err.value)
    (tmp_path / "last.pt").write_bytes(b"")
    with pytest.raises(EndoError, match="pass --resume to continue it or --force"):
        check_run_dir(tmp_path, resume=False, force=False)

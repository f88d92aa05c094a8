"""Video reader/writer: frame times from the sidecar and from the container, lengths, atomic writes, bad input."""

import numpy as np
import pytest

from endocal.errors import EndoError
from endocal.video import VideoReader, frame_times_path, read_frame_times, write_video


def _frames(n, w=96, h=64):
    # Horizontal bars whose position encodes the frame index, robust to mp4v compression.
    for i in range(n):
        frame = np.zeros((h, w, 3), np.uint8)
        frame[:, : 4 * (i + 1)] = 255
        yield frame


def test_write_and_read_with_sidecar(tmp_path):
    times = 1000.0 + np.cumsum(np.r_[0.0, np.full(19, 1 / 30) + 0.002 * np.sin(np.arange(19))])
    path = write_video(tmp_path / "clip.mp4", _frames(20), fps=30.0, frame_times=times)
    sidecar = frame_times_path(path)
    assert sidecar.name == "clip.frames.csv" and sidecar.read_text().startswith("frame,time\n")
    frames, read_times = read_frame_times(sidecar)
    np.testing.assert_array_equal(frames, np.arange(20))
    np.testing.assert_allclose(read_times, times, atol=1e-9)
    reader = VideoReader(path, frame_times=sidecar)
    assert len(reader) == 20 and reader.size == (96, 64) and reader.fps == pytest.approx(30.0)
    items = list(reader)
    assert [i for i, _, _ in items] == list(range(20))
    np.testing.assert_allclose([t for _, t, _ in items], times, atol=1e-9)
    # The frame content survives: the white bar of frame i is 4 (i + 1) px wide.
    widths = [int((f[32, :, 0] > 128).sum()) for _, _, f in items]
    assert all(abs(wd - 4 * (i + 1)) <= 1 for i, wd in enumerate(widths))
    assert not list(tmp_path.glob(".*part*"))


def test_reuse_buffer_yields_the_same_frames_in_one_array(tmp_path):
    path = write_video(tmp_path / "clip.mp4", _frames(12), fps=30.0)
    fresh = [(t, f) for _, t, f in VideoReader(path, threads=1)]
    seen = []
    for i, t, frame in VideoReader(path, threads=1, reuse_buffer=True):
        assert t == fresh[i][0]
        np.testing.assert_array_equal(frame, fresh[i][1])
        seen.append(frame)
    assert len(seen) == 12 and all(f is seen[0] for f in seen)
    assert len({f.ctypes.data for _, f in fresh}) > 1


def test_container_times_without_sidecar(tmp_path):
    path = write_video(tmp_path / "clip.mp4", _frames(15), fps=25.0)
    assert not frame_times_path(path).exists()
    reader = VideoReader(path)
    assert len(reader) == 15
    times = np.array([t for _, t, _ in reader])
    np.testing.assert_allclose(times, np.arange(15) / 25.0, atol=1e-6)


def test_unopenable_video(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video")
    with pytest.raises(EndoError, match="cannot open video"):
        VideoReader(bad)
    with pytest.raises(EndoError, match="does not exist"):
        VideoReader(tmp_path / "missing.mp4")


def test_sidecar_mismatch_and_bad_csv(tmp_path):
    path = write_video(tmp_path / "clip.mp4", _frames(5), fps=30.0)
    short = tmp_path / "short.csv"
    short.write_text("frame,time\n0,0.0\n1,0.1\n")
    with pytest.raises(EndoError, match="frame-times file lists 2|more frames"):
        list(VideoReader(path, frame_times=short))
    noheader = tmp_path / "noheader.csv"
    noheader.write_text("0,0.0\n")
    with pytest.raises(EndoError, match="header"):
        read_frame_times(noheader)
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("frame,time\n0,abc\n")
    with pytest.raises(EndoError, match="garbage.csv:2"):
        read_frame_times(garbage)
    empty = tmp_path / "empty.csv"
    empty.write_text("frame,time\n")
    with pytest.raises(EndoError, match="empty.csv lists no frames"):
        read_frame_times(empty)


def test_write_refuses_mismatched_times_and_overwrite(tmp_path):
    with pytest.raises(EndoError, match="5 frames written but 3"):
        write_video(tmp_path / "a.mp4", _frames(5), fps=30.0, frame_times=np.arange(3.0))
    assert not (tmp_path / "a.mp4").exists() and not list(tmp_path.iterdir())
    write_video(tmp_path / "b.mp4", _frames(2), fps=30.0)
    with pytest.raises(EndoError, match="--force"):
        write_video(tmp_path / "b.mp4", _frames(2), fps=30.0, force=False)


def test_a_write_the_writer_dropped_is_an_error_not_a_short_video(tmp_path, monkeypatch):
    # OpenCV's VideoWriter loses frames on a full disk or past a file-size limit without a word: simulate wrote
    # mp4s cut off without their index and said it had. A writer that drops every frame after the third:
    import cv2

    class Dropping:
        def __init__(self, *args):
            self.writer, self.count = real(*args), 0

        def isOpened(self):
            return self.writer.isOpened()

        def write(self, frame):
            self.count += 1
            if self.count <= 3:
                self.writer.write(frame)

        def release(self):
            self.writer.release()

    real = cv2.VideoWriter
    monkeypatch.setattr(cv2, "VideoWriter", Dropping)
    with pytest.raises(OSError, match="only 3 of 8 frames were written") as err:
        write_video(tmp_path / "clip.mp4", _frames(8), fps=30.0, frame_times=np.arange(8.0))
    assert err.value.filename == str(tmp_path / "clip.mp4")
    assert not list(tmp_path.iterdir())


def test_first_pass_reuses_the_opening_capture_and_equals_later_passes(tmp_path):
    # The capture opened (and first frame decoded) to check the file serves the first iteration; passes after it
    # reopen the file. Every pass, and a reader with one decoder thread, yields the same frames and times.
    path = write_video(tmp_path / "clip.mp4", _frames(12), fps=25.0)
    reader = VideoReader(path)
    passes = [list(reader), list(reader), list(VideoReader(path, threads=1))]
    for items in passes:
        assert [i for i, _, _ in items] == list(range(12))
        np.testing.assert_allclose([t for _, t, _ in items], np.arange(12) / 25.0, atol=1e-6)
    for items in passes[1:]:
        assert all(np.array_equal(a, b) for (_, _, a), (_, _, b) in zip(passes[0], items, strict=True))
    assert len(reader) == 12

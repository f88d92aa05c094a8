"""endocal.artifacts: atomic writes and what a failed one says."""

import errno

import pytest

from endocal.artifacts import atomic_path


def test_a_failed_write_names_the_output_and_leaves_nothing(tmp_path):
    # Path.write_text, savefig and torch's writer raise OSError without a file name (or with the hidden temporary):
    # the user's message named no file ("No space left on device; the disk is full").
    out = tmp_path / "report.json"
    out.write_text("the user's earlier report")
    for filename in (None, "temporary"):
        with pytest.raises(OSError) as err, atomic_path(out) as tmp:
            tmp.write_text("half")
            raise OSError(errno.ENOSPC, "No space left on device", *([str(tmp)] if filename else []))
        assert err.value.errno == errno.ENOSPC and err.value.filename == str(out)
        assert out.read_text() == "the user's earlier report"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]
    # An error about another file keeps its own name.
    with pytest.raises(OSError) as err, atomic_path(out):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", "input.csv")
    assert err.value.filename == "input.csv"


def test_outputs_behind_symbolic_links_are_written_through(tmp_path):
    # A link as --out was replaced by a regular file or folder, and its target kept the old output.
    from endocal.writable import replacing_folder

    (tmp_path / "target.json").write_text("old")
    (tmp_path / "link.json").symlink_to(tmp_path / "target.json")
    with atomic_path(tmp_path / "link.json") as tmp:
        tmp.write_text("new")
    assert (tmp_path / "link.json").is_symlink() and (tmp_path / "target.json").read_text() == "new"
    (tmp_path / "reports" / "report").mkdir(parents=True)
    (tmp_path / "reports" / "report" / "report.json").write_text("old")
    (tmp_path / "report").symlink_to(tmp_path / "reports" / "report")
    with replacing_folder(tmp_path / "report", force=True, earlier=("report.json",)) as part:
        (part / "report.json").write_text("new")
    assert (tmp_path / "report").is_symlink()
    assert (tmp_path / "reports" / "report" / "report.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "report", "reports", "target.json"]


def test_a_mount_point_as_output_folder_is_refused_before_the_work(tmp_path, monkeypatch):
    # Its output was written beside it, on another disk, and the final rename failed after the whole run.
    import os

    from endocal.errors import EndoError
    from endocal.writable import replacing_folder

    mounted = tmp_path / "disk"
    mounted.mkdir()
    monkeypatch.setattr(os.path, "ismount", lambda p: os.fspath(p) == os.fspath(mounted))
    with pytest.raises(EndoError, match="is a mount point"), replacing_folder(mounted, True, ("report.json",)):
        raise AssertionError("the block ran")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["disk"]

"""Output folders: checked before any work (a command that will fail to write says so at once, not after minutes)
and written whole (into a hidden folder beside the output, which replaces it only once everything is in it)."""

from __future__ import annotations

import glob
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from endocal.errors import EndoError

MIN_FREE_BYTES = 16 << 20  # below this a disk counts as full: no artifact endo writes is smaller


def _existing(folder: Path) -> Path:
    """``folder``, or the nearest folder above it that exists (where it will be created)."""
    existing = folder.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    return existing


def check_room(folder: str | os.PathLike, needed_bytes: int, what: str) -> None:
    """EndoError when the disk holding ``folder`` has less than ``needed_bytes`` free (``what`` is being written).

    HDF5 cannot recover from a disk that fills up while it writes (its file object then crashes the interpreter
    when it is freed), so builds check the room they need before they start.
    """
    existing = _existing(Path(folder))
    free = shutil.disk_usage(existing).free
    if free < needed_bytes:
        raise EndoError(f"writing {what} needs about {needed_bytes >> 20} MiB but the disk holding {existing} has "
                        f"{free >> 20} MiB free; free space or choose another --out")


def check_writable(folder: str | os.PathLike, what: str = "--out") -> None:
    """EndoError unless a file can be created in ``folder`` (or, where it does not exist yet, in the nearest folder
    above it, where it will be created) and that disk has ``MIN_FREE_BYTES`` free.

    The test creates and removes a temporary file: permission bits alone do not tell (root ignores them, a
    read-only mount keeps them).
    """
    target = Path(folder).absolute()
    existing = _existing(target)
    if not existing.is_dir():
        raise EndoError(f"{what} {target}: {existing} is a file, not a folder; choose another {what}")
    try:
        fd, probe = tempfile.mkstemp(prefix=".endo-write-test.", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise EndoError(f"{what} {target}: cannot write in {existing} ({err.strerror or err}); choose a folder you "
                        "may write") from None
    free = shutil.disk_usage(existing).free
    if free < MIN_FREE_BYTES:
        raise EndoError(f"{what} {target}: the disk holding {existing} is full ({free >> 20} MiB free); free space "
                        "or choose another folder")


def check_out_folder(out_dir: str | os.PathLike, force: bool, earlier: tuple[str, ...]) -> None:
    """Refuse an ``out_dir`` that is a file, or a folder that holds anything unless ``force`` (EndoError, one line):
    nothing a user already has is overwritten without ``--force``. Even with ``force`` a non-empty folder is replaced
    only when it holds one of ``earlier`` (paths inside it that an earlier output of the same command has, e.g.
    ``report.json``): a mistyped ``--out`` (the dataset, a home folder) is refused, not deleted."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise EndoError(f"{out_dir} exists and is not a folder; choose another output folder")
    if not out_dir.is_dir() or not any(out_dir.iterdir()):
        return
    ours = any((out_dir / name).exists() for name in earlier)
    if not ours:
        raise EndoError(f"{out_dir} exists and is not empty, and holds no {' or '.join(earlier)} of an earlier run: "
                        "choose another folder (or empty this one); --force replaces only an earlier run's folder")
    if not force:
        raise EndoError(f"{out_dir} exists and is not empty (an earlier run); pass --force to replace the folder "
                        "and everything in it, or choose another folder")


def remove_stale_parts(out_dir: str | os.PathLike) -> list[Path]:
    """Delete the hidden ``.<name>.*.part`` folders that a killed command writing ``out_dir`` left beside it;
    returns them. A folder whose name carries the id of a process still running is that process's, and is kept."""
    out_dir = Path(out_dir)
    removed = []
    for part in out_dir.parent.glob(f".{glob.escape(out_dir.name)}.*.part"):
        owner = re.search(r"\.pid(\d+)\.", part.name[len(out_dir.name) + 1:])
        if not part.is_dir() or (owner is not None and _process_alive(int(owner.group(1)))):
            continue
        shutil.rmtree(part, ignore_errors=True)
        removed.append(part)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process
        return True
    return True


@contextmanager
def replacing_folder(out_dir: str | os.PathLike, force: bool, earlier: tuple[str, ...]) -> Iterator[Path]:
    """A fresh hidden folder beside ``out_dir`` to write the whole output into; when the block ends it becomes
    ``out_dir`` (an old ``out_dir``, allowed by ``force``, is removed only then), and when the block raises it is
    deleted and ``out_dir`` stays as it was. Checks ``out_dir`` first (``check_out_folder`` with ``earlier``) and
    removes what killed runs left (``remove_stale_parts``)."""
    # Resolved: "." has no name to put a hidden folder beside, and a symbolic link is written through (replacing
    # the link itself would leave its target as it was).
    out_dir = Path(out_dir).resolve()
    check_out_folder(out_dir, force, earlier)
    if os.path.ismount(out_dir):
        raise EndoError(f"{out_dir} is a mount point, which the finished output cannot be renamed onto; give a "
                        f"folder inside it, e.g. {out_dir / 'out'}")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_parts(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.pid{os.getpid()}.", suffix=".part", dir=out_dir.parent))
    try:
        yield tmp
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
        # mkdtemp makes the folder private; give the output a normal folder's permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(out_dir, 0o777 & ~umask)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

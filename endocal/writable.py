"""Output folders checked before any work: a command that will fail to write says so at once, not after minutes."""

from __future__ import annotations

import os
import shutil
import tempfile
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

"""What a failure means to the user: one line saying what went wrong and what to do, and the exit code."""

from __future__ import annotations

import errno

from endocal.errors import EndoError, SettingError

_OS_HINTS = {
    errno.ENOSPC: "the disk is full; free space (or choose another --out) and rerun",
    errno.EDQUOT: "the disk quota is exceeded; free space (or choose another --out) and rerun",
    errno.EFBIG: "the file is larger than this shell's file-size limit (ulimit -f); raise the limit and rerun",
    errno.EROFS: "the file system is read-only; choose a writable --out",
    errno.EACCES: "fix its permissions (to read a file, or to write in a folder), or choose another path",
    errno.EPERM: "fix its permissions (to read a file, or to write in a folder), or choose another path",
    errno.ELOOP: "a symbolic link loops back on itself; fix or remove the link",
    errno.ENAMETOOLONG: "a path is too long (or a symbolic link loops); shorten it",
    errno.ENOENT: "no such file or folder; check the path",
    errno.EISDIR: "a folder stands where a file is expected; check the path",
    errno.ENOTDIR: "a file stands where a folder is expected; check the path",
}


def describe_failure(err: BaseException) -> tuple[str, int] | None:
    """``(one-line message, exit code)`` for a failure the user can act on; None for a bug (keep its traceback).

    An ``EndoError`` is its own message (exit 2; a ``SettingError`` names the setting by its flag); an ``OSError``
    names its file and says what to do (exit 1); a file that is not UTF-8 gives the byte and its offset;
    ``RuntimeError`` only counts for a symbolic-link loop (``Path.resolve`` raises it) and for torch's allocators
    running out of memory (CPU, and CUDA's ``torch.OutOfMemoryError``), one line like numpy's ``MemoryError``.
    """
    if isinstance(err, SettingError):  # named by its flag, as the user typed it (plot_sequence -> --plot-sequence)
        return f"--{err.setting.replace('_', '-')} {err.value!r} {err.problem}", 2
    if isinstance(err, EndoError):
        return str(err), 2
    if isinstance(err, OSError):
        where = " -> ".join(str(f) for f in (err.filename, err.filename2) if f is not None)
        hint = _OS_HINTS.get(err.errno or -1, "check the path, the disk and the permissions")
        reason = " ".join((err.strerror or str(err) or type(err).__name__).split())  # HDF5's span lines
        return f"{where + ': ' if where else ''}{reason}; {hint}", 1
    if isinstance(err, UnicodeDecodeError):
        return (f"a file is not UTF-8 text (byte 0x{err.object[err.start]:02x} at offset {err.start}); "
                "save it as UTF-8", 1)
    if isinstance(err, UnicodeError):
        return f"{err}; use UTF-8 file names and text", 1
    if isinstance(err, RuntimeError) and "symlink loop" in str(err).lower():
        return f"{err}; fix or remove the looping symbolic link", 1
    text = str(err).lower()
    if isinstance(err, MemoryError) or (isinstance(err, RuntimeError) and ("can't allocate memory" in text
                                                                           or "out of memory" in text)):
        return (f"out of memory ({' '.join(str(err).split()) or type(err).__name__}); free memory, or use a smaller "
                "--batch, preset or --size, or fewer --workers", 1)
    return None

"""Text files read as UTF-8 (a byte-order mark allowed), with one clear error when a file is not."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import Any

from endocal.errors import EndoError


def _looks_utf16(data: bytes) -> bool:
    """UTF-16 (or UTF-32) text: a byte-order mark, or mostly NUL bytes at every other position (ASCII in UTF-16)."""
    if data[:2] in (b"\xff\xfe", b"\xfe\xff") or data[:4] == b"\x00\x00\xfe\xff":
        return True
    head = data[:4096]
    half = len(head) // 2
    return half >= 8 and max(head[0::2].count(0), head[1::2].count(0)) >= 0.9 * half


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    """The text of ``path`` decoded as UTF-8 (a leading BOM dropped); EndoError naming the file, the first byte that
    is not UTF-8 and its offset (Latin-1 or Windows-1252 exports are the usual cause), or saying that it is UTF-16
    text or a binary file (NUL bytes: a checkpoint or a video given for a text file)."""
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        if _looks_utf16(data):
            raise EndoError(f"{what} {path} is UTF-16 text (as PowerShell and Excel's Unicode text write it); save it "
                            "as UTF-8") from None
        if b"\x00" in data[:4096]:  # no text export holds NUL bytes: another kind of file (a checkpoint, a video)
            kind = "" if what == "file" else f" ({what})"
            raise EndoError(f"{path} is a binary file, not text{kind}; check that it is the file meant here") from None
        start = err.start + (3 if data.startswith(b"\xef\xbb\xbf") else 0)
        raise EndoError(f"{what} {path} is not UTF-8 text: byte 0x{data[start]:02x} at offset {start}; save it as "
                        "UTF-8 (it looks like Latin-1 / Windows-1252)") from None


def cv_path(path: str | os.PathLike, what: str = "file") -> str:
    """``path`` as the string OpenCV takes; EndoError when its name holds bytes that are not UTF-8 (OpenCV's Python
    binding crashes the interpreter on those rather than raising)."""
    text = os.fspath(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        shown = text.encode("utf-8", "backslashreplace").decode("utf-8")
        raise EndoError(f"{what} {shown}: the path holds bytes that are not UTF-8, which OpenCV cannot open; rename "
                        "the file or folder") from None
    return text


def write_image(path: str | os.PathLike, image: Any, shown: str | os.PathLike | None = None) -> None:
    """``cv2.imwrite`` that raises instead of returning False: an ``OSError`` naming ``shown`` (default ``path``;
    the final name where ``path`` is its temporary), ENOSPC when the disk is (nearly) full, else EIO."""
    import cv2

    if not cv2.imwrite(cv_path(path, "image"), image):
        full = shutil.disk_usage(Path(path).parent).free < (1 << 20)
        reason = "No space left on device" if full else "OpenCV could not write the image"
        raise OSError(errno.ENOSPC if full else errno.EIO, reason, os.fspath(shown or path))

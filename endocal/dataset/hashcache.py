"""SHA-256 of dataset shards remembered by (path, size, mtime, ctime, inode), so a check that runs before every
training run re-reads only the shards that changed since it last hashed them."""

from __future__ import annotations

import json
import os
from pathlib import Path

from endocal.artifacts import sha256_file, write_json

CACHE_NAME = ".sha256-cache.json"
STAMP = ("st_size", "st_mtime_ns", "st_ctime_ns", "st_ino")


class HashCache:
    """Hashes of the files under ``root``, kept in ``root/.sha256-cache.json``.

    An entry is reused only while the file's size, modification and status-change times (ns) and inode are those it
    was hashed at. Any write changes the mtime and the ctime, and a file renamed over it has another inode; a tool
    that restores the mtime (``touch -r``, ``os.utime``, ``rsync -t``) cannot restore the ctime, so a changed shard
    is always re-hashed. A folder that cannot be written (a read-only copy of a dataset) just hashes every time.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.path = Path(root) / CACHE_NAME
        self.root = Path(root)
        self.entries: dict[str, list] = {}
        self.changed = False
        try:
            entries = json.loads(self.path.read_text())
        except (OSError, ValueError):
            entries = {}
        if isinstance(entries, dict):
            self.entries = {k: v for k, v in entries.items() if isinstance(v, list) and len(v) == len(STAMP) + 1}

    def sha256(self, path: str | os.PathLike) -> str:
        """The file's SHA-256 (hex), from the cache when its size, times and inode are unchanged."""
        path = Path(path)
        stat = path.stat()
        key = path.relative_to(self.root).as_posix() if path.is_relative_to(self.root) else str(path.resolve())
        stamp = [getattr(stat, field) for field in STAMP]
        entry = self.entries.get(key)
        if entry is not None and entry[:-1] == stamp and isinstance(entry[-1], str):
            return entry[-1]
        digest = sha256_file(path)
        self.entries[key] = [*stamp, digest]
        self.changed = True
        return digest

    def save(self) -> None:
        """Write the cache (atomically) if an entry changed; a folder that cannot be written is left as it is."""
        if not self.changed:
            return
        try:
            write_json(self.path, self.entries)
        except OSError:
            return
        self.changed = False

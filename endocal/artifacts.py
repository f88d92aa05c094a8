"""Self-describing artifacts: atomic writes, SHA-256 of inputs, and the common header every JSON output carries."""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import platform
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from endocal.errors import EndoError, no_file
from endocal.textfile import read_text


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    with open(path, "rb") as f:
        # One reused read buffer: 6 % less CPU than a fresh 1 MiB block per read (BENCHMARKS.md, dataset build).
        return hashlib.file_digest(f, "sha256").hexdigest()


class Hashed(NamedTuple):
    """An input whose SHA-256 was taken from the bytes a command read, for ``header``: hashing the path again when
    the artifact is written would name a file replaced in between (a checkpoint ``endo train`` rewrote)."""

    path: str | os.PathLike
    sha256: str


def input_sha256(path: str | os.PathLike | Hashed) -> str:
    """SHA-256 of an input as ``header`` records it: a file's bytes, or for an image folder each image's name and
    SHA-256 in name order (``endocal.detections.source_sha256``, the key of the corner cache)."""
    if isinstance(path, Hashed):
        return path.sha256
    if Path(path).is_dir():
        from endocal.detections import source_sha256

        return source_sha256(path)
    return sha256_file(path)


def header(schema: str, version: int, config: Mapping[str, Any] | None = None,
           inputs: Mapping[str, str | os.PathLike | Hashed] | None = None) -> dict[str, Any]:
    """Common artifact header: schema name and version, tool version, config, and each input's absolute path and
    SHA-256 (``input_sha256``)."""
    from endocal import __version__

    return {
        "schema": schema,
        "schema_version": version,
        "created_by": f"endo {__version__}",
        "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "config": dict(config or {}),
        # Absolute: the artifact is read from other working folders than the one it was made in.
        "inputs": {name: {"path": str(Path(p.path if isinstance(p, Hashed) else p).absolute()),
                          "sha256": input_sha256(p)} for name, p in (inputs or {}).items()},
    }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, force: bool = True, suffix: str = ".part") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block finishes without error.

    With ``force=False`` an existing ``path`` is refused (nothing a user has is overwritten silently). ``suffix`` ends
    the temporary name (writers that pick the container from the extension, like OpenCV's, need the real one). A
    symbolic link at ``path`` is written through to its target. An ``OSError`` of the block that names no file, or
    the temporary, is raised again naming ``path``.
    """
    path = Path(path)
    if path.exists() and not force:
        raise EndoError(f"{path} exists; pass --force to overwrite it")
    if path.is_symlink():  # written through: replacing the link itself would leave its target as it was
        path = path.resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
        except OSError as err:  # a write's error names no file (Path.write_text, a failed close): name the output
            if err.filename is None or str(err.filename) == str(tmp_path):
                raise OSError(err.errno, err.strerror or str(err), str(path)) from None
            raise
        # mkstemp makes the file private (0600); give the result a normal file's permissions.
        umask = os.umask(0)
        os.umask(umask)
        if tmp_path.is_file():
            os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_paths(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """``atomic_path`` for outputs that belong together (a JSON and its picture): a temporary for each, all renamed
    onto their paths only when the block finishes, so a failure in any write replaces none of them."""
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(atomic_path(path, suffix=f".part{Path(path).suffix}")) for path in paths]


def write_json(path: str | os.PathLike, data: Mapping[str, Any], force: bool = True) -> Path:
    """Write ``data`` as indented JSON atomically (numpy arrays become lists)."""
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")
    return Path(path)


def read_toml(path: str | os.PathLike, what: str, hint: str) -> dict[str, Any]:
    """Parse a TOML file; a missing file or bad syntax is one EndoError naming ``what`` it is (``hint``: what to do)."""
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise no_file(path, f"{what} {path} does not exist; {hint}", f"{what} file", ".toml")
    try:
        return tomllib.loads(read_text(path, what))
    except tomllib.TOMLDecodeError as err:
        raise EndoError(f"{path} is not valid TOML ({err}); fix the syntax") from None


def read_json(path: str | os.PathLike, schema: str | None = None, max_version: int | None = None) -> dict[str, Any]:
    """Read a JSON artifact, checking its schema name and that its version is one this code understands."""
    path = Path(path)
    if not path.is_file():
        raise no_file(path, f"{path} does not exist", "JSON file", ".json")
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as err:
        raise EndoError(f"{path} is not valid JSON ({err}); regenerate it") from None
    if not isinstance(data, dict):
        raise EndoError(f"{path} holds a JSON {type(data).__name__}, not an endo artifact; regenerate it")
    if schema is not None and data.get("schema") != schema:
        raise EndoError(f"{path} is a {data.get('schema')!r} file, expected {schema!r}")
    if schema is not None and "schema_version" not in data:
        raise EndoError(f"{path} has no schema_version; regenerate it")
    version = data.get("schema_version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise EndoError(f"{path}: schema_version {version!r} is not an integer; regenerate it")
    if max_version is not None and version > max_version:
        raise EndoError(
            f"{path} has schema version {data.get('schema_version')}, this endo reads up to {max_version}; upgrade endo"
        )
    return data

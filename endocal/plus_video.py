"""PLUS tracked video buffers (``.igs.mha`` with image data): the frames and their times, read like a video.

A PLUS sequence file (docs/formats.md) is a 3-D MetaImage ``DimSize = W H N`` whose header also carries per-frame
fields (``Seq_Frame0000_Timestamp``, ``..._ImageStatus``, ``..._ProbeToTrackerTransform``); the pixel block
follows the header (``ElementDataFile = LOCAL``), raw or zlib-compressed (``CompressedData = True``), x fastest,
``ElementNumberOfChannels`` interleaved (1 grey or 3 RGB), 8-bit (``MET_UCHAR``). The tool transforms of the same
file are read by ``endocal.tracking.plus.read_plus_sequence``; both use the filtered ``Timestamp`` (PLUS's own
clock), so video and tracker share one clock. Frames whose ``ImageStatus`` is not OK hold no image and are skipped.
Pixels are used as stored (no ``UltrasoundImageOrientation`` flip).
"""

from __future__ import annotations

import os
import re
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from endocal.errors import EndoError

_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(Timestamp|UnfilteredTimestamp|ImageStatus)\s*=\s*(.*)$")


def is_plus_video(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a MetaImage file (``.mha``): a PLUS sequence file, possibly with image data."""
    return Path(path).name.lower().endswith(".mha")


def _read_header(path: Path) -> tuple[dict[str, str], dict[int, dict[str, str]], int]:
    """The MetaImage keys, the per-frame time/status fields and the byte offset of the pixel block."""
    keys: dict[str, str] = {}
    frames: dict[int, dict[str, str]] = {}
    with open(path, "rb") as f:
        while True:
            raw = f.readline()
            if not raw:
                raise EndoError(f"{path}: no ElementDataFile line; not a complete MetaImage (.mha) file")
            text = raw.decode("latin-1").strip()
            m = _FRAME_FIELD.match(text)
            if m:
                frames.setdefault(int(m.group(1)), {})[m.group(2)] = m.group(3).strip()
            elif "=" in text and not text.startswith("Seq_Frame"):
                key, value = text.split("=", 1)
                keys[key.strip()] = value.strip()
            if text.startswith("ElementDataFile"):
                return keys, frames, f.tell()


class PlusVideoReader:
    """Sequential reader of a PLUS ``.igs.mha`` with image data, yielding ``(index, time_s, frame_bgr)`` like
    ``endocal.video.VideoReader``: ``fps``, ``size`` (width, height), ``frame_count_hint`` and ``len()``.

    Times are the frames' filtered ``Timestamp`` (``UnfilteredTimestamp`` when none is filtered). EndoError for a
    header-only file (a tracker buffer), a pixel type other than 8-bit, or a truncated pixel block.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise EndoError(f"video {self.path} does not exist")
        keys, fields, self._offset = _read_header(self.path)
        try:
            width, height, count = (int(v) for v in keys.get("DimSize", "").split())
            self._channels = int(keys.get("ElementNumberOfChannels", "1"))
        except ValueError:
            raise EndoError(f"{self.path}: DimSize must be 'width height frames'; not a PLUS video buffer") from None
        if keys.get("ElementType") != "MET_UCHAR" or self._channels not in (1, 3):
            raise EndoError(f"{self.path}: only 8-bit grey or RGB images are read (ElementType "
                            f"{keys.get('ElementType')}, {self._channels} channels); export the video as MET_UCHAR")
        data_file = keys.get("ElementDataFile", "")
        if width * height > 1 and data_file not in ("", "LOCAL"):
            raise EndoError(f"{self.path} keeps its pixels in a separate file ({data_file}), which is not read; save "
                            "the buffer with ElementDataFile = LOCAL (PLUS's default, e.g. from fCal or 3D Slicer)")
        if width * height <= 1 or data_file != "LOCAL":
            raise EndoError(f"{self.path} holds no image data (a tracker-only buffer?); give the tracked video "
                            "buffer, or this file as the tracker log only")
        self._compressed = keys.get("CompressedData", "False").lower() == "true"
        self.size = (width, height)
        order = sorted(fields)
        if len(order) != count:
            raise EndoError(f"{self.path}: {count} frames in DimSize but {len(order)} with per-frame fields")
        time_key = "Timestamp" if any("Timestamp" in fields[i] for i in order) else "UnfilteredTimestamp"
        try:
            times = np.array([float(fields[i].get(time_key, "nan")) for i in order])
        except ValueError:
            raise EndoError(f"{self.path}: a frame's {time_key} is not a number") from None
        self._ok = np.array([fields[i].get("ImageStatus", "OK").strip().upper() == "OK" for i in order])
        if np.any(~np.isfinite(times[self._ok])) or np.any(np.diff(times[self._ok]) <= 0):
            raise EndoError(f"{self.path}: frame {time_key}s must be numbers that increase")
        self._times = times[self._ok]
        self.frame_count_hint = len(self._times)
        self.fps = float(1.0 / np.median(np.diff(self._times))) if len(self._times) > 1 else 0.0

    def __len__(self) -> int:
        return len(self._times)

    @property
    def times(self) -> np.ndarray:
        """Capture times (s) of the frames with an image, in file order."""
        return self._times.copy()

    def _chunks(self) -> Iterator[bytes]:
        """The pixel block, decompressed on the fly, in pieces of about 1 MiB."""
        inflate = zlib.decompressobj() if self._compressed else None
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            while chunk := f.read(1 << 20):
                try:
                    yield inflate.decompress(chunk) if inflate is not None else chunk
                except zlib.error as err:
                    raise EndoError(f"{self.path}: the compressed pixel data is corrupt ({err})") from None

    def __iter__(self) -> Iterator[tuple[int, float, np.ndarray]]:
        import cv2

        width, height = self.size
        frame_bytes = width * height * self._channels
        buffer = bytearray()
        kept = 0
        chunks = self._chunks()
        for k, has_image in enumerate(self._ok):
            while len(buffer) < frame_bytes:
                chunk = next(chunks, None)
                if chunk is None:
                    raise EndoError(f"{self.path}: pixel data ends in frame {k} of {len(self._ok)} (truncated file)")
                buffer += chunk
            pixels = np.frombuffer(bytes(buffer[:frame_bytes]), np.uint8).reshape(height, width, self._channels)
            del buffer[:frame_bytes]
            if not has_image:
                continue
            code = cv2.COLOR_GRAY2BGR if self._channels == 1 else cv2.COLOR_RGB2BGR
            yield kept, float(self._times[kept]), cv2.cvtColor(pixels, code)
            kept += 1

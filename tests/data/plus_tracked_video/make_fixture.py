"""Write EndoscopeTracked.igs.mha: a small PLUS tracked video buffer (RGB image data + tool transforms).

Run from the repository root: ``python3 tests/data/plus_tracked_video/make_fixture.py``. Deterministic: the file
is fully defined by the formulas below (tests check against the same formulas):

* 12 frames, 48 x 40 px RGB (``ElementNumberOfChannels = 3``), uncompressed; frame k is black with a lit disc
  (centre (24, 20), radius 16) of colour R = 100 + 5k, G = 80, B = 60 + k, and one white pixel at (x = 4 + k, y = 3).
* ``Timestamp`` = 1000 + k / 30 + 0.0001 * (k % 3) (filtered), ``UnfilteredTimestamp`` = Timestamp + 0.002.
* ``EndoscopeToTrackerTransform``: rotation of 2k degrees about z, translation (k, 2k, 100) mm; frame 5 is INVALID
  (with an identity matrix written, as PLUS does). ``ReferenceToTrackerTransform``: identity, always OK.
* Frame 9 has ``ImageStatus = INVALID`` (its pixel slot is written, but it carries no image).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

OUT = Path(__file__).with_name("EndoscopeTracked.igs.mha")
N, W, H = 12, 48, 40


def frame_pixels(k: int) -> np.ndarray:
    """Frame k as RGB (H, W, 3) uint8."""
    v, u = np.mgrid[0:H, 0:W]
    image = np.zeros((H, W, 3), np.uint8)
    image[(u - 24) ** 2 + (v - 20) ** 2 <= 16**2] = (100 + 5 * k, 80, 60 + k)
    image[3, 4 + k] = 255
    return image


def endoscope_pose(k: int) -> np.ndarray:
    """T_tracker_endoscope (4x4, mm) of frame k."""
    a = np.deg2rad(2.0 * k)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = (k, 2 * k, 100.0)
    return T


def timestamp(k: int) -> float:
    return 1000.0 + k / 30.0 + 0.0001 * (k % 3)


def main() -> None:
    lines = ["ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
             "BinaryDataByteOrderMSB = False", "CenterOfRotation = 0 0 0", "CompressedData = False",
             f"DimSize = {W} {H} {N}", "Kinds = domain domain list", "ElementNumberOfChannels = 3",
             "ElementSpacing = 1 1 1", "ElementType = MET_UCHAR", "Offset = 0 0 0",
             "TransformMatrix = 1 0 0 0 1 0 0 0 1", "UltrasoundImageOrientation = MF"]
    for k in range(N):
        invalid = k == 5
        T = np.eye(4) if invalid else endoscope_pose(k)
        prefix = f"Seq_Frame{k:04d}_"
        lines += [f"{prefix}EndoscopeToTrackerTransform = {' '.join(f'{x:.9g}' for x in T.ravel())}",
                  f"{prefix}EndoscopeToTrackerTransformStatus = {'INVALID' if invalid else 'OK'}",
                  f"{prefix}ReferenceToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                  f"{prefix}ReferenceToTrackerTransformStatus = OK",
                  f"{prefix}FrameNumber = {700 + 2 * k}",
                  f"{prefix}Timestamp = {timestamp(k):.6f}",
                  f"{prefix}UnfilteredTimestamp = {timestamp(k) + 0.002:.6f}",
                  f"{prefix}ImageStatus = {'INVALID' if k == 9 else 'OK'}"]
    lines.append("ElementDataFile = LOCAL")
    pixels = b"".join(frame_pixels(k).tobytes() for k in range(N))
    OUT.write_bytes(("\n".join(lines) + "\n").encode("latin-1") + pixels)


if __name__ == "__main__":
    main()

"""One board definition for every calibration step: parse ``--board``, store it in camera.json, read it back.

A board is an ``endocal.checkerboard.BoardSpec`` (inner corners ``COLSxROWS`` plus a square side) or an
``endocal.charuco.CharucoSpec`` (``charuco:SXxSY:SQUARE_MM:MARKER_MM:DICT[:legacy]``). Both answer the same questions:
``detect(image, fov) -> (ids, corners) | None`` (corner ids index ``object_points``, so a partial view counts),
``object_points(ids)``, ``n_corners``, ``orientation_unique``, ``text`` and ``to_dict``.
"""

from __future__ import annotations

import os
from typing import Any

from endocal.charuco import CharucoSpec, mm_text
from endocal.checkerboard import BoardSpec
from endocal.errors import EndoError

Board = BoardSpec | CharucoSpec


def parse_board(text: str, square_mm: float | None = None) -> Board:
    """A board from a ``--board`` string: ``charuco:...`` (its sizes are in the string; ``square_mm``, if given,
    must agree) or a checkerboard's inner corners ``COLSxROWS`` with ``square_mm`` (required)."""
    if text.strip().lower().startswith("charuco:"):
        board = CharucoSpec.parse(text)
        if square_mm is not None and abs(square_mm - board.square_mm) > 1e-9:
            raise EndoError(f"a square side of {mm_text(square_mm)} mm disagrees with the "
                            f"{mm_text(board.square_mm)} mm squares of {board.text}; give no separate square side "
                            "for a ChArUco board")
        return board
    if square_mm is None:
        raise EndoError(f"a checkerboard {text!r} needs its square side (mm); give it with --square (or square_mm "
                        "in session.toml)")
    return BoardSpec.parse(text, square_mm)


def board_from_dict(d: dict[str, Any]) -> Board:
    """The board of a ``to_dict`` block (a block without ``type`` is a checkerboard, as older files wrote it)."""
    try:
        if d.get("type", "checkerboard") == "charuco":
            return CharucoSpec(int(d["squares_x"]), int(d["squares_y"]), float(d["square_mm"]), float(d["marker_mm"]),
                               str(d["dictionary"]), bool(d.get("legacy", False)))
        return BoardSpec(int(d["cols"]), int(d["rows"]), float(d["square_mm"]))
    except (KeyError, TypeError, ValueError) as err:
        raise EndoError(f"board block {d!r} is incomplete ({type(err).__name__}: {err})") from None


def board_dict(board: Board) -> dict[str, Any]:
    """The block that ``board_from_dict`` reads, with ``type`` and the ``--board`` text."""
    d = board.to_dict()
    d.setdefault("type", "checkerboard")
    d["text"] = board.text
    return d


def camera_board(camera_json: str | os.PathLike) -> Board | None:
    """The board a camera.json was calibrated with (its ``config.board`` block), or None when it records none."""
    from endocal.artifacts import read_json
    from endocal.camera import CAMERA_SCHEMA, CAMERA_SCHEMA_VERSION

    doc = read_json(camera_json, CAMERA_SCHEMA, CAMERA_SCHEMA_VERSION)
    block = doc.get("config", {}).get("board")
    return board_from_dict(block) if isinstance(block, dict) else None


def resolve_board(camera_json: str | os.PathLike, text: str | None, square_mm: float | None) -> Board:
    """The board for hand-eye: the one stored in camera.json; an explicit board ``text`` / ``square_mm`` must agree
    with it (EndoError otherwise), and is required when camera.json does not record one."""
    stored = camera_board(camera_json)
    if stored is None:
        if text is None:
            raise EndoError(f"{camera_json} does not record its board; give the board (and a checkerboard's square "
                            "side)")
        return parse_board(text, square_mm)
    if text is None and square_mm is None:
        return stored
    text = stored.text if text is None else text
    if square_mm is None and not text.strip().lower().startswith("charuco:"):
        square_mm = stored.square_mm
    given = parse_board(text, square_mm)
    if given != stored:
        raise EndoError(f"the board given is a {describe(given)}, but {camera_json} was calibrated with a "
                        f"{describe(stored)}; give none to use the stored board")
    return stored


def describe(board: Board) -> str:
    """A board in words, for messages: ``9x6 checkerboard of 2.5 mm squares`` or its ChArUco ``--board`` text."""
    if isinstance(board, CharucoSpec):
        return f"ChArUco board {board.text}"
    return f"{board.text} checkerboard of {mm_text(board.square_mm)} mm squares"

"""Real laparoscope corners (scikit-surgerycalibration's fixture): our pinhole calibration reproduces its RMS."""

from pathlib import Path

import numpy as np
import pytest

from endocal.errors import EndoError
from endocal.intrinsics import calibrate_intrinsics

DATA = Path(__file__).parent / "data" / "sksurgery_laparoscope_calibration"


def load_views():
    board = np.loadtxt(DATA / "chessboard_14_10_3.txt")
    paths = sorted((DATA / "left").glob("left-*.png.points.txt"), key=lambda p: int(p.name.split("-")[1].split(".")[0]))
    return board, [np.loadtxt(p) for p in paths], [p.name.split(".")[0] for p in paths]


def test_matches_scikit_surgery_rms():
    board, corners, names = load_views()
    assert board.shape == (140, 3) and len(corners) == 9 and all(c.shape == (140, 2) for c in corners)
    camera, report = calibrate_intrinsics([board] * 9, corners, (1920, 1080), "pinhole", flags=0, view_ids=names)
    # scikit-surgerycalibration's test_mono_left_video_calibration asserts 0.57759896 (+-1e-6) on the same data.
    assert report.rms_px == pytest.approx(0.57759896, abs=1e-5)
    assert report.views == names and report.dropped == []
    assert camera.fx == pytest.approx(2007.32, abs=0.05) and camera.cy == pytest.approx(619.10, abs=0.05)
    assert report.tilt_spread_deg > 10
    assert set(report.uncertainties) >= {"fx", "fy", "cx", "cy"} and 0 < report.uncertainties["fx"] < 50
    assert report.to_dict()["views_used"] == 9


def test_an_outlier_view_is_dropped_with_its_reason():
    board, corners, names = load_views()
    bad = corners[3].copy()
    bad[::7] += 9.0  # every 7th corner 9 px off: a mis-detected view
    camera, report = calibrate_intrinsics([board] * 9, corners[:3] + [bad] + corners[4:], (1920, 1080),
                                          view_ids=names)
    assert [d["view"] for d in report.dropped] == [names[3]]
    assert "median" in report.dropped[0]["reason"]
    assert report.rms_px < 0.6 and names[3] not in report.views


def test_an_outlier_kept_at_the_view_floor_is_a_warning():
    board, corners, names = load_views()
    views = [c.copy() for c in corners[:6]]
    views[2][::7] += 9.0  # the same mis-detection, but only 6 views: dropping it would leave 5
    _, report = calibrate_intrinsics([board] * 6, views, (1920, 1080), view_ids=names[:6])
    assert report.dropped == [] and names[2] in report.views
    assert any(f"view {names[2]}" in w and "was kept" in w for w in report.warnings)
    _, clean = calibrate_intrinsics([board] * 9, corners, (1920, 1080), view_ids=names)
    assert clean.warnings == []


def test_a_distortion_that_folds_inside_the_image_is_found():
    from endocal.camera import CameraModel, FovCircle
    from endocal.intrinsics import fold_radius

    K = np.array([[420.0, 0, 320], [0, 420.0, 240], [0, 0, 1]])
    folding = CameraModel("pinhole", 640, 480, K, np.array([-0.5, 0, 0, 0, 0]))
    # r (1 - 0.5 r^2) grows until r^2 = 2/3, where it reaches sqrt(2/3) * 2/3 = 0.544, inside the 0.95 corner reach
    assert fold_radius(folding) == pytest.approx(np.sqrt(2 / 3) * 2 / 3, abs=1e-3)
    assert fold_radius(CameraModel("pinhole", 640, 480, K, np.array([-0.1, 0, 0, 0, 0]))) is None
    assert fold_radius(folding.with_fov(FovCircle(320, 240, 200))) is None  # the lit disc ends before the fold


def test_too_few_views_and_unknown_model():
    board, corners, _ = load_views()
    with pytest.raises(EndoError, match="only 3 usable board views"):
        calibrate_intrinsics([board] * 3, corners[:3], (1920, 1080))
    with pytest.raises(EndoError, match="unknown camera model"):
        calibrate_intrinsics([board] * 9, corners, (1920, 1080), "kannala")

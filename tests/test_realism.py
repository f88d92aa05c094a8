"""The realism figures against frames whose figures are known by construction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from endocal.camera import FovCircle
from endocal.realism import REAL, TARGETS, meets_targets, realism_figures, realism_rows
from endocal.scores import texture_score

S = 160


@pytest.fixture(scope="module")
def mask() -> np.ndarray:
    return FovCircle((S - 1) / 2, (S - 1) / 2, 0.47 * S).mask(S, S)


def _flat(rgb: tuple[int, int, int], n: int) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (n, S, S, 3)).copy()


def test_flat_frames(mask):
    frames = _flat((160, 100, 90), 10)
    frames[:, :, : S // 2] = (20, 12, 10)  # the left half is a shadow darker than 30 in grey
    frames[3, 80, 100] = (250, 250, 250)  # one glint in one frame
    fig = realism_figures([frames], mask)
    left = mask[:, : S // 2].sum() / mask.sum()
    assert fig.frames == 10 and fig.pairs == 6
    assert fig.dark_share == pytest.approx(left, abs=1e-9)
    assert fig.glint_frames == pytest.approx(0.1)
    outer = mask.sum() - mask[:, : S // 2].sum()
    red = 160 * outer + 20 * mask[:, : S // 2].sum() + (250 - 160) / 10
    green = 100 * outer + 12 * mask[:, : S // 2].sum() + (250 - 100) / 10
    assert fig.red_green == pytest.approx(red / green, rel=1e-9)
    # A flat frame has no texture away from the shadow edge and too few features to match.
    assert fig.texture_p50 < 10 and fig.texture_in_band == 0.0
    assert fig.pairs_below_15 == 1.0
    # BGR input gives the same figures with the channels read the other way round.
    assert realism_figures([frames[..., ::-1]], mask, rgb=False).red_green == pytest.approx(fig.red_green)


def test_textured_frames_match_under_a_shift(mask):
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (S + 40, S + 40)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    frames = np.stack([np.repeat(base[10 + k // 2:10 + k // 2 + S, 10:10 + S, None], 3, axis=2) for k in range(12)])
    fig = realism_figures([frames, frames[::-1]], mask)
    assert fig.pairs == 2 * 8
    assert fig.pairs_below_15 == 0.0  # a 2 px translation of a rich image matches everywhere
    assert fig.keypoints_p5 > 30
    assert fig.texture_p50 > 10


def test_real_figures_meet_their_own_targets():
    assert all(meets_targets(REAL).values())
    # A band's edges are in it, a figure just past them is not, and only that figure fails.
    for name, (lo, hi) in TARGETS.items():
        for value, inside in ((lo, True), (hi, True), (lo - 0.01, False), (hi + 0.01, False)):
            met = meets_targets(dataclasses.replace(REAL, **{name: value}))
            assert met[name] is inside and all(ok for other, ok in met.items() if other != name), (name, value)
    assert set(TARGETS) <= set(REAL.as_dict())
    rows = realism_rows([REAL, REAL])
    assert len(rows) == len(REAL.as_dict()) and all(len(r) == 4 for r in rows)
    assert ("red / green mean ratio", "1.60", "1.60", "1.60") in rows


def test_frames_of_another_size_are_scored_at_160(mask):
    """The figures are defined at 160 x 160: a 96 px dataset's texture score of one scene was 28 where 22 at 160."""
    import cv2

    rng = np.random.default_rng(1)
    big = np.stack([cv2.GaussianBlur(rng.uniform(0, 255, (2 * S, 2 * S, 3)).astype(np.float32), (0, 0), 2.5)
                    for _ in range(8)])
    big = np.clip((big - 127.5) * 6 + 127.5, 0, 255).astype(np.uint8)
    big_mask = FovCircle(S - 0.5, S - 0.5, 0.94 * S).mask(2 * S, 2 * S)
    fig = realism_figures([big], big_mask)
    small = np.stack([cv2.resize(f, (S, S), interpolation=cv2.INTER_AREA) for f in big])
    small_mask = cv2.resize(big_mask.astype(np.float32), (S, S), interpolation=cv2.INTER_AREA) >= 0.5
    assert fig == realism_figures([small], small_mask)
    native = np.median([texture_score(f[..., ::-1], big_mask) for f in big])
    assert fig.texture_p50 > 1.5 * native  # halving the size doubles a blurred image's gradients

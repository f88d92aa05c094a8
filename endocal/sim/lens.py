"""What happens on the endoscope's optic rather than in the scene: a fluid film or smear over part of the lens, and
near-contact washout (the tip touches mucosa: the light floods the sensor and the image defocuses).

``LensState`` is the optic's state during one frame (applied to the linear image before sensor noise);
``lens_schedule`` draws a sequence's events: a film that drifts over part of the lens, thickens and clears, and
short washout bursts. Challenge sequences carry them most of the time, ordinary ones rarely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endocal.sim.motion import bspline_curve


@dataclass(frozen=True)
class LensState:
    """``film`` (H, W) float32 opacity in [0, 1] of a fluid film (or None) and ``washout`` in [0, 1]."""

    film: np.ndarray | None = None
    washout: float = 0.0

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The linear image (H, W, 3) seen through the film (a blurred, hazy, dimmer copy where it covers the lens)
        and under washout (gain towards saturation plus defocus)."""
        import cv2

        out = image
        if self.film is not None:
            # A liquid layer scatters: the scene behind it is strongly blurred and veiled by diffuse light.
            veiled = 0.6 * cv2.GaussianBlur(image, (0, 0), 0.03 * image.shape[0]) + 0.08 * float(image.mean())
            alpha = self.film[..., None]
            out = out * (1.0 - alpha) + veiled * alpha
        if self.washout > 0:
            sigma = 0.02 * image.shape[0] * self.washout
            out = cv2.GaussianBlur(out, (0, 0), sigma) if sigma > 0.3 else out
            out = out * (1.0 + 6.0 * self.washout) + 0.25 * self.washout
        return out


def _film_field(rng: np.random.Generator, size: int) -> np.ndarray:
    """A smooth random blob field (size x size), unit std, correlated over a fifth of the image."""
    import cv2

    white = rng.standard_normal((size, size)).astype(np.float32)
    field = cv2.GaussianBlur(white, (0, 0), size / 5.0, borderType=cv2.BORDER_REFLECT)
    return field / (field.std() + 1e-9)


def lens_schedule(rng: np.random.Generator, n_frames: int, fps: float, size: int,
                  challenge: bool) -> list[LensState | None]:
    """Per-frame lens states of one sequence. A film covers 25-60 % of the lens for most of a challenge sequence
    (and for a stretch in one ordinary sequence in five); washout bursts of 0.2-0.6 s hit a challenge sequence every
    2 s or so (ordinary ones every 15 s)."""
    duration = max((n_frames - 1) / fps, 1e-3)
    t = np.arange(n_frames) / fps
    film_on = challenge or rng.random() < 0.2
    films: list[np.ndarray | None] = [None] * n_frames
    if film_on:
        field = _film_field(rng, 2 * size)
        cover = rng.uniform(0.25, 0.6)
        level = float(np.quantile(field, 1.0 - cover))
        strength = bspline_curve(rng.uniform(0.5, 1.0, max(4, int(duration / 0.7))) if challenge else
                                 np.r_[0.0, rng.uniform(0.4, 0.9, 2), 0.0], duration)(t)
        drift = np.cumsum(rng.normal(0, 1.5, (n_frames, 2)), axis=0) + size / 2
        for i in range(n_frames):
            x0, y0 = np.clip(drift[i].astype(int), 0, size - 1)
            alpha = np.clip((field[y0:y0 + size, x0:x0 + size] - level) * 1.5, 0.0, 1.0) * strength[i]
            films[i] = alpha.astype(np.float32) if alpha.max() > 0.02 else None
    washout = np.zeros(n_frames)
    rate = 0.5 if challenge else 1.0 / 15.0
    for _ in range(rng.poisson(rate * duration)):
        centre, width = rng.uniform(0, duration), rng.uniform(0.1, 0.3)
        washout = np.maximum(washout, np.clip(1.0 - np.abs(t - centre) / width, 0.0, 1.0))
    return [LensState(films[i], float(washout[i])) if films[i] is not None or washout[i] > 0 else None
            for i in range(n_frames)]

"""Synthetic tracked-endoscopy sessions with exact ground truth (``endo simulate``).

``simulate_session`` writes a whole session (calibration recording, endoscopy sequences, tracker logs,
session.toml, truth.json); ``simulate_calibration`` writes one checkerboard calibration recording on its own.
"""

from endocal.lazy import lazy_exports

__all__ = ["simulate_calibration", "simulate_session"]


# Lazy re-exports keep `import endocal.sim` cheap (no scipy/OpenCV until a simulation runs).
__getattr__ = lazy_exports(__name__, {"simulate_session": "session", "simulate_calibration": "calibration"})

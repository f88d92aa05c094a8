"""Synthetic tracked-endoscopy sessions with exact ground truth (``endo simulate``).

``simulate_session`` writes a whole session (calibration recording, endoscopy sequences, tracker logs,
session.toml, truth.json); ``simulate_calibration`` writes one checkerboard calibration recording on its own.
"""

__all__ = ["simulate_calibration", "simulate_session"]


def __getattr__(name: str):
    # Lazy re-exports keep `import endocal.sim` cheap (no scipy/OpenCV until a simulation runs).
    if name == "simulate_session":
        from endocal.sim.session import simulate_session

        return simulate_session
    if name == "simulate_calibration":
        from endocal.sim.calibration import simulate_calibration

        return simulate_calibration
    raise AttributeError(name)

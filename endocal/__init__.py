"""endocal: stage one of endo. Calibration, tracking, synchronisation and dataset export (never imports torch)."""

from endocal.errors import EndoError

__version__ = "0.1.0"

__all__ = ["EndoError", "__version__", "calibrate_intrinsics", "solve_handeye"]


def __getattr__(name: str):
    # Lazy re-exports keep `import endocal` cheap (no cv2 until a function needs it).
    if name == "calibrate_intrinsics":
        from endocal.intrinsics import calibrate_intrinsics

        return calibrate_intrinsics
    if name == "solve_handeye":
        from endocal.handeye import solve_handeye

        return solve_handeye
    raise AttributeError(name)

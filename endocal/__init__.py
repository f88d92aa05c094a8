"""endocal: stage one of endo. Calibration, tracking, synchronisation and dataset export (never imports torch)."""

from endocal.errors import EndoError
from endocal.lazy import lazy_exports

__version__ = "0.1.0"

__all__ = ["EndoError", "__version__", "calibrate_intrinsics", "solve_handeye"]


# Lazy re-exports keep `import endocal` cheap (no cv2 until a function needs it).
__getattr__ = lazy_exports(__name__, {"calibrate_intrinsics": "intrinsics", "solve_handeye": "handeye"})

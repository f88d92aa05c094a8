"""Tracker logs: one reader per format, all returning ``PoseStream`` objects (one per tool)."""

from endocal.tracking.read import read_tracker
from endocal.tracking.stream import PoseStream

__all__ = ["PoseStream", "read_tracker"]

"""Synthetic tracked-endoscopy sessions with exact ground truth (``endo simulate``)."""

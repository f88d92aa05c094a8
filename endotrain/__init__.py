"""endotrain: stage two of endo. The diffusion motion policy, its training, and evaluation against baselines."""

__version__ = "0.1.0"

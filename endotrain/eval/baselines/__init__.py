"""Baselines and external trajectories: import (TUM, COLMAP/GLOMAP), Sim(3) alignment, sanity predictors, SfM."""

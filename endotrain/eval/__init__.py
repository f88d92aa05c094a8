"""Evaluation of stage two: the protocol (``evaluate``), metrics, the report (tables and figures) and the baselines.

Pure NumPy: nothing here imports torch at module level (a policy checkpoint is loaded only when one is evaluated).
"""

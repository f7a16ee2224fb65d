"""Regression comparisons between methods or solver versions over many logs, the baseline
gate, and ``uwb-compare``. Imports :mod:`analyses.metrics` and :mod:`workbench.replay`.
"""

"""Range calibration (per-anchor bias and scale fitted against truth) and ``uwb-calibrate``.

Imports the pure stages and :mod:`workbench.logformat` (the command reads logs).
"""

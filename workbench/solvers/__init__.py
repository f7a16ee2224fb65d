"""Measurements -> fixes: hyperbolic TDoA (batched Gauss-Newton, scipy TRF, Chan & Ho), TWR
trilateration and the two-anchor mode, and Cramer-Rao bounds. Every solver returns a
:class:`fixes.FixBatch`. Pure: imports :mod:`workbench.model`, numpy and scipy only.
"""

"""Fixes or single measurements -> tracks: the constant-velocity range EKF with the tag's
range bias. Pure: imports :mod:`workbench.model`, :mod:`workbench.solvers`, numpy, scipy
and filterpy only.
"""

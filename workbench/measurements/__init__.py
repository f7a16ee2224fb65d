"""Epochs -> measurements: clock-mapped TDoA per anchor pair, DS-TWR ranges from six
timestamps. Pure: imports :mod:`workbench.model`, :mod:`workbench.solvers` (the physical
gate), numpy and pandas.
"""

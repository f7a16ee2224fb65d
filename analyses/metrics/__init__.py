"""Error statistics of fixes against truth (RMSE, CEP, % within a radius).

Pure: imports numpy, pandas and :mod:`workbench.model` only.
"""

"""The paper's Table II reproduced with its bounds (``uwb-table2``).

Imports :mod:`analyses.metrics`, :mod:`workbench.replay` and the pure stages.
"""

"""Two-way ranging: DS-TWR ranges, calibration, trilateration solvers, two-anchor mode, tracking.

Modules, each one layer: :mod:`ranging` (time of flight from six timestamps),
:mod:`exchanges` (POLL/RESP/FINAL lines -> exchanges -> ranges), :mod:`calibration`
(per-anchor bias and scale), :mod:`epochs` (latest range per anchor in a window),
:mod:`solvers` (closed form, Powell, BFGS, TRF, batched LM on one cost),
:mod:`twoanchor` (bounds and history), :mod:`ekf` (tracker over single ranges),
:mod:`params` and :mod:`methods` (the registry entries and :func:`methods.run_twr`).
"""

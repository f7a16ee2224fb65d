"""Position solvers: hyperbolic TDoA (scipy TRF, batched Gauss-Newton, Chan & Ho) and bounds.

Pure numpy/scipy. Every solver returns a :class:`FixBatch` with one row per epoch.
"""

from __future__ import annotations

from workbench.solvers.chan import solve_tdoa_chan
from workbench.solvers.crb import crb_tdoa, crb_toa
from workbench.solvers.fixes import FixBatch, FixStatus, SolverError
from workbench.solvers.problem import Loss
from workbench.solvers.tdoa import Method, gate_physical, solve_tdoa

__all__ = [
    "FixBatch",
    "FixStatus",
    "Loss",
    "Method",
    "SolverError",
    "crb_tdoa",
    "crb_toa",
    "gate_physical",
    "solve_tdoa",
    "solve_tdoa_chan",
]

"""Exceptions of the TWR package: one base, a subclass per failure."""

from __future__ import annotations

from workbench.errors import MethodError
from workbench.solvers.fixes import SolverError


class TwrError(MethodError):
    """Base of the TWR package's errors: bad ranging input, solver input or configuration."""


class GeometryError(TwrError, SolverError):
    """Anchors or ranges that cannot give a fix (too few anchors, bad shapes, non-finite values)."""


class CalibrationError(TwrError):
    """A range calibration cannot be fitted (no truth, too few distances, a bad stations file)."""

"""How much worse a metric may get (:class:`Tolerance`), and the error of a bad baseline or
tolerance. Light on purpose: the command line builds its defaults from it before loading
the numeric stack.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from workbench.model.errors import WorkbenchError


class BaselineError(WorkbenchError):
    """A baseline file that is missing, not JSON, of another format or version, or damaged."""


@dataclass(frozen=True)
class Tolerance:
    """How much worse a metric may get, and how the bootstrap decides.

    A length metric regresses beyond max(abs_m, rel x baseline value); a percentage
    beyond pct_points. ``confidence`` is the two-sided level of the interval.
    """

    abs_m: float = 0.005
    rel: float = 0.02
    pct_points: float = 1.0
    confidence: float = 0.95
    n_boot: int = 1000
    seed: int = 0
    #: Fewer frames in common than this (or than half the shorter run): compare unpaired.
    min_pairs: int = 20

    def __post_init__(self) -> None:
        if not (self.abs_m >= 0 and self.rel >= 0 and self.pct_points >= 0):
            raise BaselineError("tolerances must be >= 0")
        if not 0 < self.confidence < 1:
            raise BaselineError(f"confidence must be in (0, 1), got {self.confidence}")
        if self.n_boot < 100:
            raise BaselineError(f"the bootstrap needs at least 100 resamples, got {self.n_boot}")

    def threshold(self, unit: str, base_value: float) -> float:
        """Return the allowed change of a metric in ``unit`` ("m" or "%") from ``base_value``."""
        if unit == "%":
            return self.pct_points
        if not math.isfinite(base_value):
            return self.abs_m
        return max(self.abs_m, self.rel * abs(base_value))

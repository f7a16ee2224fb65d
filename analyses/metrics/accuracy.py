"""Position-error metrics: errors against truth and their summary statistics (pure numpy).

Conventions. An error is the Euclidean distance between a fix and the truth, horizontal
(x, y) in 2-D and 3-D otherwise; NaN marks a fix that does not exist (rejected, or no truth).
Magnitude statistics (RMSE, mean, median/CEP50, CEP95, max) are over the existing fixes;
``pct_within`` and ``availability`` are over all of them, so a missing fix is never "within"
a radius (as in the paper's "percentage of points out of 1000").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.model.errors import WorkbenchError


class MetricsError(WorkbenchError, ValueError):
    """Errors or estimates of the wrong shape, a negative error, or a bad percentile."""


def position_errors_m(est_xyz_m: np.ndarray, truth_xyz_m: np.ndarray, dims: int) -> np.ndarray:
    """Return the errors (n,) metres of estimates (n, 3) against truth (n, 3).

    ``dims`` = 2 measures in the x-y plane (z ignored, it may be NaN); 3 in space.
    """
    if dims not in (2, 3):
        raise MetricsError(f"dims must be 2 or 3, got {dims!r}")
    est, truth = np.asarray(est_xyz_m, dtype=float), np.asarray(truth_xyz_m, dtype=float)
    if est.shape != truth.shape or est.ndim != 2 or est.shape[1] < dims:
        raise MetricsError(f"estimates {est.shape} and truth {truth.shape} must both be (n, 3)")
    diff = est[:, :dims] - truth[:, :dims]
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def _valid(err_m: np.ndarray) -> np.ndarray:
    err = np.asarray(err_m, dtype=float).ravel()
    if np.any(err[np.isfinite(err)] < 0):
        raise MetricsError("errors must be >= 0")
    return err[np.isfinite(err)]


def rmse_m(err_m: np.ndarray) -> float:
    """Return the root mean square of the existing errors, metres (NaN if none)."""
    e = _valid(err_m)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def mean_m(err_m: np.ndarray) -> float:
    """Return the mean of the existing errors, metres (NaN if none)."""
    e = _valid(err_m)
    return float(e.mean()) if e.size else float("nan")


def cep_m(err_m: np.ndarray, pct: float) -> float:
    """Return the radius holding ``pct`` % of the existing fixes (linear interpolation)."""
    if not 0 <= pct <= 100:
        raise MetricsError(f"pct must be in 0..100, got {pct!r}")
    e = _valid(err_m)
    return float(np.percentile(e, pct)) if e.size else float("nan")


def median_m(err_m: np.ndarray) -> float:
    """Return the median error (CEP50), metres."""
    return cep_m(err_m, 50.0)


def max_m(err_m: np.ndarray) -> float:
    """Return the largest existing error, metres (NaN if none)."""
    e = _valid(err_m)
    return float(e.max()) if e.size else float("nan")


def pct_within(err_m: np.ndarray, r_m: float) -> float:
    """Return the percentage of all fixes with error <= r_m; a missing fix counts as outside."""
    err = np.asarray(err_m, dtype=float).ravel()
    if err.size == 0:
        return float("nan")
    _valid(err)
    with np.errstate(invalid="ignore"):
        return float(100.0 * np.count_nonzero(err <= r_m) / err.size)


def availability(err_m: np.ndarray) -> float:
    """Return the fraction (0..1) of fixes that exist (finite error)."""
    err = np.asarray(err_m, dtype=float).ravel()
    return float(np.isfinite(err).mean()) if err.size else float("nan")


@dataclass(frozen=True)
class ErrorSummary:
    """Summary statistics of a set of position errors (see the module's conventions)."""

    n: int
    n_valid: int
    availability: float
    rmse_m: float
    mean_m: float
    cep50_m: float
    cep95_m: float
    max_m: float
    pct_within_10cm: float
    pct_within_20cm: float


def summarize(err_m: np.ndarray) -> ErrorSummary:
    """Return the ErrorSummary of errors (n,) metres, NaN = missing fix."""
    err = np.asarray(err_m, dtype=float).ravel()
    return ErrorSummary(
        n=int(err.size),
        n_valid=int(_valid(err).size),
        availability=availability(err),
        rmse_m=rmse_m(err),
        mean_m=mean_m(err),
        cep50_m=median_m(err),
        cep95_m=cep_m(err, 95.0),
        max_m=max_m(err),
        pct_within_10cm=pct_within(err, 0.10),
        pct_within_20cm=pct_within(err, 0.20),
    )


#: The running tally's bins: log-spaced from ``_TALLY_LO_M`` to ``_TALLY_HI_M``, each
#: ``_TALLY_STEP`` wide in ln(error), so a percentile read from them is within 0.05 % of
#: the exact one (errors outside the span fall in the end bins, clamped to the extremes).
_TALLY_LO_M, _TALLY_HI_M, _TALLY_STEP = 1e-6, 1e4, 1e-3
_TALLY_BINS = int(np.ceil(np.log(_TALLY_HI_M / _TALLY_LO_M) / _TALLY_STEP))


@dataclass
class ErrorTally:
    """The summary of errors seen a batch at a time, in bounded memory (a streamed replay of
    any length): the count, the sum of squares and the extremes exactly; up to
    ``exact_max`` errors also the errors themselves, so the RMSE and percentiles are those
    of :func:`rmse_m` and :func:`cep_m` over all of them; past that, the percentiles from
    a histogram of ln(error) in bins 0.1 % wide (within 0.05 % of the exact ones, about
    180 kB whatever the count)."""

    n: int = 0
    sum_sq: float = 0.0
    smallest: float = float("inf")
    largest: float = float("-inf")
    counts: np.ndarray = field(default_factory=lambda: np.zeros(_TALLY_BINS, np.int64))
    #: Errors kept exactly at most (8 MB); past them only the histogram is read.
    exact_max: int = 1 << 20
    _kept: list[np.ndarray] | None = field(default_factory=list, repr=False)

    def add(self, err_m: np.ndarray) -> None:
        """Count the existing errors of ``err_m`` (metres; NaN: a missing fix, skipped)."""
        e = _valid(err_m)
        if not e.size:
            return
        self.n += int(e.size)
        self.sum_sq += float(np.dot(e, e))
        if self._kept is not None and self.n <= self.exact_max:
            self._kept.append(e)
        else:
            self._kept = None
        self.smallest = min(self.smallest, float(e.min()))
        self.largest = max(self.largest, float(e.max()))
        with np.errstate(divide="ignore"):
            k = np.floor(np.log(e / _TALLY_LO_M) / _TALLY_STEP)
        self.counts += np.bincount(np.clip(k, 0, _TALLY_BINS - 1).astype(np.intp),
                                   minlength=_TALLY_BINS)

    def rmse_m(self) -> float:
        """Return the root mean square error, metres (NaN if none)."""
        if self._kept is not None:
            return rmse_m(self._exact())
        return float(np.sqrt(self.sum_sq / self.n)) if self.n else float("nan")

    def cep_m(self, pct: float) -> float:
        """Return the radius holding ``pct`` % of the errors, as :func:`cep_m` interpolates
        between the two errors of its rank, each read as the geometric middle of its bin
        clamped to the smallest and largest error, which are exact (NaN if none); while the
        errors are kept, :func:`cep_m` of them."""
        if not 0 <= pct <= 100:
            raise MetricsError(f"pct must be in 0..100, got {pct!r}")
        if self._kept is not None:
            return cep_m(self._exact(), pct)
        rank = pct / 100.0 * (self.n - 1)  # np.percentile's linear rank, 0-based
        lo = np.floor(rank)
        order = np.array([lo, min(lo + 1, self.n - 1)])
        k = np.searchsorted(np.cumsum(self.counts), order, side="right")
        mid = np.clip(_TALLY_LO_M * np.exp((k + 0.5) * _TALLY_STEP), self.smallest, self.largest)
        mid = np.where(order == 0, self.smallest, np.where(order == self.n - 1, self.largest, mid))
        return float(mid[0] + (rank - lo) * (mid[1] - mid[0]))

    def _exact(self) -> np.ndarray:
        """Return the errors kept, as one array (joining them once)."""
        kept = self._kept or []
        if len(kept) > 1:
            self._kept = kept = [np.concatenate(kept)]
        return kept[0] if kept else np.empty(0)

"""The solvers' shared result type, status vocabulary and input error."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from workbench.model.errors import SolverError


class FixStatus(enum.StrEnum):
    """Why a fix was accepted or rejected; the values are what ``FixBatch.status`` holds."""

    OK = "ok"
    TOO_FEW_MEASUREMENTS = "too_few_measurements"
    NO_CONVERGENCE = "no_convergence"
    RESIDUAL_GATE = "residual_gate"
    PHYSICAL_GATE = "physical_gate"
    SINGULAR_GEOMETRY = "singular_geometry"
    MISSING_REFERENCE = "missing_reference"
    NO_REAL_ROOT = "no_real_root"
    DIVERGED = "diverged"


#: Width of the numpy unicode dtype of ``FixBatch.status``.
STATUS_DTYPE = np.dtype(f"<U{max(len(s.value) for s in FixStatus)}")


@dataclass(frozen=True)
class FixBatch:
    """Position fixes of a batch of n epochs, one row each.

    xyz_m : (n, 3) metres; z is NaN in 2-D; a row is NaN unless status is "ok".
    cov_m2 : (n, 3, 3) m^2, (J^T W J)^-1 at the solution; NaN unless status is "ok"
        (the z row and column are NaN in 2-D).
    residual_rms_m : (n,) RMS of the unwhitened residuals of the measurements used, metres
        (NaN when nothing was solved).
    n_meas : (n,) measurements used in the final solution.
    status : (n,) str, a :class:`FixStatus` value.
    """

    xyz_m: np.ndarray
    cov_m2: np.ndarray
    residual_rms_m: np.ndarray
    n_meas: np.ndarray
    status: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz_m.shape[0])

    @property
    def ok(self) -> np.ndarray:
        """Return a (n,) bool mask of the accepted fixes."""
        return self.status == FixStatus.OK.value


def empty_batch(
    n: int, status: FixStatus = FixStatus.TOO_FEW_MEASUREMENTS
) -> dict[str, np.ndarray]:
    """Return mutable arrays for a FixBatch of n rows, every row unsolved with ``status``."""
    return {
        "xyz_m": np.full((n, 3), np.nan),
        "cov_m2": np.full((n, 3, 3), np.nan),
        "residual_rms_m": np.full(n, np.nan),
        "n_meas": np.zeros(n, dtype=np.int64),
        "status": np.full(n, status.value, dtype=STATUS_DTYPE),
    }


def finish_batch(parts: dict[str, np.ndarray], dims: int) -> FixBatch:
    """Return the FixBatch of ``parts``, blanking the position of every rejected row."""
    bad = parts["status"] != FixStatus.OK.value
    parts["xyz_m"][bad] = np.nan
    parts["cov_m2"][bad] = np.nan
    if dims == 2:
        parts["xyz_m"][:, 2] = np.nan
        parts["cov_m2"][:, 2, :] = np.nan
        parts["cov_m2"][:, :, 2] = np.nan
    return FixBatch(**parts)


def normalize_bounds(
    bounds: tuple[np.ndarray, np.ndarray] | None, dims: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return (low, high) arrays (dims,) in metres; infinite when ``bounds`` is None."""
    if bounds is None:
        return np.full(dims, -np.inf), np.full(dims, np.inf)
    try:
        low, high = (np.asarray(b, dtype=float).ravel() for b in bounds)
    except (TypeError, ValueError) as err:
        raise SolverError(f"bounds must be a pair (low, high) of 3 numbers each: {err}") from err
    if low.shape not in ((3,), (dims,)) or high.shape != low.shape:
        raise SolverError(f"bounds must be two arrays of 3 (or {dims}) numbers, got {low.shape}")
    low, high = low[:dims], high[:dims]
    if np.any(np.isnan(low)) or np.any(np.isnan(high)) or np.any(low >= high):
        raise SolverError(f"bounds must satisfy low < high, got low={low} high={high}")
    return low, high


def anchors_array(anchors_m: np.ndarray, dims: int) -> np.ndarray:
    """Return the anchors as (K, dims) float; raises SolverError unless (K, 3) and finite."""
    if dims not in (2, 3):
        raise SolverError(f"dims must be 2 or 3, got {dims!r}")
    a = np.asarray(anchors_m, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
        raise SolverError(f"anchors_m must be (K, 3), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SolverError("anchors_m must be finite")
    return a[:, :dims]

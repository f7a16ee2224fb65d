"""Measurement builder: mapped arrival times -> TDoA per anchor pair, with covariance.

For a frame heard by anchors with sync-node arrival times tau_k (ticks) and
variances v_k (clock model + one RX timestamp, ticks^2):

* ``reference`` pairs: ddiff_k = c (tau_k - tau_ref) = |p - k| - |p - ref| for every
  other anchor k. Every difference shares the reference's error, so the covariance is
  R = diag(v_k) + v_ref 1 1^T (sigma^2 (I + 1 1^T) for equal variances), which makes the
  weighted solution independent of the choice of reference.
* ``all`` pairs: every pair (a, b), a < b, once, with independent errors
  sigma^2 = v_a + v_b assumed (the full covariance of all pairs is singular).

The physical gate then drops any difference at least as long as its anchors' baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.measurements.params import MeasurementParams, PairMode, Reference
from workbench.model.constants import TICK_M
from workbench.solvers.tdoa import gate_physical


@dataclass(frozen=True)
class TdoaBatch:
    """Padded TDoA measurements of n fixes (the solver contract's layout).

    pair_a, pair_b (n, P) anchor indices (-1: padding); ddiff_m (n, P) (NaN: padding or
    gated out); measured_m (n, P) the differences before gating; sigma_m (n, P);
    cov_m2 (n, P, P) or None; gated (n, P) True where the physical gate removed the
    measurement; n_anchors (n,) anchors with a mapped time.
    """

    pair_a: np.ndarray
    pair_b: np.ndarray
    ddiff_m: np.ndarray
    measured_m: np.ndarray
    sigma_m: np.ndarray
    cov_m2: np.ndarray | None
    gated: np.ndarray
    n_anchors: np.ndarray

    def rows(self, idx: np.ndarray) -> TdoaBatch:
        """Return the measurements of fixes ``idx`` (self when that is every fix, in order)."""
        if len(idx) == len(self.pair_a) and np.array_equal(idx, np.arange(len(idx))):
            return self
        return TdoaBatch(
            self.pair_a[idx],
            self.pair_b[idx],
            self.ddiff_m[idx],
            self.measured_m[idx],
            self.sigma_m[idx],
            None if self.cov_m2 is None else self.cov_m2[idx],
            self.gated[idx],
            self.n_anchors[idx],
        )

    @property
    def used(self) -> np.ndarray:
        """Return (n, P) True where a measurement goes to the solver."""
        return (self.pair_a >= 0) & np.isfinite(self.ddiff_m)


def distinct_anchors(
    pair_a: np.ndarray, pair_b: np.ndarray, used: np.ndarray, k_count: int
) -> np.ndarray:
    """Return (n,) the number of distinct anchors among the ``used`` (n, P) pairs of each fix."""
    seen = np.zeros((len(pair_a), k_count + 1), dtype=bool)
    rows = np.arange(len(pair_a))[:, None]
    seen[rows, np.where(used, pair_a, k_count)] = True
    seen[rows, np.where(used, pair_b, k_count)] = True
    return seen[:, :k_count].sum(axis=1)


def anchor_variances_m2(
    var_clock_ticks2: np.ndarray, rx_var_ticks2: float, with_clock: bool
) -> np.ndarray:
    """Return (n, K) arrival variances, m^2: one RX timestamp (+ the clock model's)."""
    clock = np.nan_to_num(np.asarray(var_clock_ticks2, dtype=float))
    return (rx_var_ticks2 + (clock if with_clock else np.zeros_like(clock))) * TICK_M**2


def reference_index(t_sync: np.ndarray, rxp_dbm: np.ndarray, choice: Reference) -> np.ndarray:
    """Return (n,) the reference anchor of each frame (-1 when no anchor has a time)."""
    valid = np.isfinite(t_sync)
    if choice is Reference.STRONGEST:
        power = np.where(valid, np.nan_to_num(rxp_dbm, nan=-1e9), -np.inf)
        ref = np.argmax(power, axis=1)
    else:
        ref = np.argmax(valid, axis=1)
    return np.where(valid.any(axis=1), ref, -1)


def _reference_pairs(
    t_sync: np.ndarray, v_m2: np.ndarray, ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (pair_a, pair_b, ddiff_m, var_b_m2) (n, K-1), valid pairs first in anchor order."""
    n, k_count = t_sync.shape
    p = max(k_count - 1, 1)
    other = np.isfinite(t_sync) & (np.arange(k_count)[None, :] != ref[:, None])
    cell = np.flatnonzero(other)  # row-major: each frame's anchors in order
    row, col = np.divmod(cell, k_count)
    per_row = other.sum(axis=1)
    slot = row * p + np.arange(len(cell)) - np.repeat(np.cumsum(per_row) - per_row, per_row)
    b = np.full(n * p, -1, dtype=np.int64)
    b[slot] = col
    t_flat = t_sync.reshape(-1)
    dd = np.full(n * p, np.nan)
    dd[slot] = (t_flat[cell] - t_flat[row * k_count + ref[row]]) * TICK_M
    var = np.ones(n * p)
    var[slot] = v_m2.reshape(-1)[cell]
    b = b.reshape(n, p)
    a = np.where(b >= 0, np.maximum(ref, 0)[:, None], -1)
    return a, b, dd.reshape(n, p), var.reshape(n, p)


def _reference_cov(var_b: np.ndarray, var_ref: np.ndarray, used: np.ndarray) -> np.ndarray:
    """Return (n, P, P): v_ref 1 1^T + diag(v_b) on the used block, identity on padding."""
    n, p = used.shape
    cov = np.broadcast_to(var_ref[:, None, None], (n, p, p)).copy()
    row, col = np.nonzero(~used)  # few: padding and gated measurements
    cov[row, col, :] = 0.0
    cov[row, :, col] = 0.0
    cov.reshape(n, p * p)[:, :: p + 1] += np.where(used, var_b, 1.0)
    return cov


def _all_pairs(
    t_sync: np.ndarray, v_m2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (pair_a, pair_b, ddiff_m, var_m2) (n, K(K-1)/2) over every anchor pair a < b."""
    k_count = t_sync.shape[1]
    ia, ib = np.triu_indices(k_count, k=1)
    valid = np.isfinite(t_sync[:, ia]) & np.isfinite(t_sync[:, ib])
    dd = np.where(valid, (t_sync[:, ib] - t_sync[:, ia]) * TICK_M, np.nan)
    a = np.where(valid, ia[None, :], -1)
    b = np.where(valid, ib[None, :], -1)
    return a, b, dd, np.where(valid, v_m2[:, ia] + v_m2[:, ib], 1.0)


def build_tdoa(
    t_sync: np.ndarray,
    var_clock_ticks2: np.ndarray,
    rxp_dbm: np.ndarray,
    anchors_m: np.ndarray,
    dims: int,
    params: MeasurementParams,
    rx_var_ticks2: float,
    physical_margin_m: float | None,
) -> TdoaBatch:
    """Return the TDoA measurements of frames with sync-node arrival times ``t_sync`` (n, K) ticks.

    ``physical_margin_m`` None turns the physical gate off.
    """
    v_m2 = anchor_variances_m2(var_clock_ticks2, rx_var_ticks2, params.clock_variance)
    n_anchors = np.isfinite(t_sync).sum(axis=1)
    if params.pairs is PairMode.ALL:
        a, b, dd, var = _all_pairs(t_sync, v_m2)
        var_ref = np.zeros(len(t_sync))
    else:
        ref = reference_index(t_sync, rxp_dbm, params.reference)
        a, b, dd, var = _reference_pairs(t_sync, v_m2, ref)
        var_ref = np.where(ref >= 0, v_m2[np.arange(len(ref)), np.maximum(ref, 0)], 0.0)
    measured = dd
    gated = np.zeros(dd.shape, dtype=bool)
    if physical_margin_m is not None and dd.size:
        used = (a >= 0) & np.isfinite(dd)
        gated = used & ~gate_physical(anchors_m, a, b, dd, physical_margin_m, dims=dims)
        dd = np.where(gated, np.nan, dd)
    used = (a >= 0) & np.isfinite(dd)
    sigma = np.sqrt(var + var_ref[:, None])
    cov = None if params.pairs is PairMode.ALL else _reference_cov(var, var_ref, used)
    return TdoaBatch(a, b, dd, measured, sigma, cov, gated, n_anchors)

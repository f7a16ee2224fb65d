"""Oscillator noise identified from a log's own SYNCs: per clock column h0, h-1, h-2, phase floor.

Anchor k's SYNC offset x_k(t_i) = anchor clock - sync-node clock + RX stamp noise is a
phase (time-deviation) series sampled every SYNC. Its overlapping Allan variance at
tau = m T (T the SYNC period) and, between two anchors, its Allan *covariance*

    C_ab(tau) = < d2_a d2_b > / (2 tau^2),   d2 = x(t + 2 tau) - 2 x(t + tau) + x(t),

are computed gap-aware on the SYNC grid (a lost SYNC only removes the second differences
that need it). The sync node's wander is in every anchor's series and nowhere else, so it
is the covariance between anchors (the N-cornered hat); each anchor's own part is what its
variance has beyond it. One weighted non-negative least-squares fit explains every entry,

    C_aa(tau) = M_a(tau) + M_s(tau),   C_ab(tau) = M_s(tau)  (a != b),
    M(tau) = 3 sigma_x^2 / tau^2 + h0 / (2 tau) + 2 ln2 h-1 + (2 pi^2 / 3) h-2 tau,

(white PM, white FM, flicker FM, random-walk FM; the convention of
:func:`workbench.clocks.base.process_noise_ticks`), with weights from each entry's
variance (its equivalent degrees of freedom, Howe's approximations), iterated on the
model, then refined by the Whittle likelihood of every SYNC (:mod:`workbench.clocks.whittle`),
whose inverse Fisher information gives the standard errors. A term that is not significant
(fitted value under twice its standard error) is reported as an upper bound: the largest
value every measured point's one-sided 95 % chi-square limit allows (at that point's
equivalent degrees of freedom), or the fit plus two standard errors where that is larger.

Robustness: SYNC receptions far off a local line through their neighbours (NLOS delays,
gross outliers) are dropped before the variances (a median-based gate); lost SYNCs are
gaps; duplicated SYNCs, reboots and 40-bit wraps are handled by epoch assembly (each
power-up is its own clock column, each sync-node power-up its own table).
"""

from __future__ import annotations

import hashlib
import logging
import math
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import SyncTable
from workbench.clocks.nnls import nnls
from workbench.clocks.whittle import whittle_fit
from workbench.model.constants import TICK_S

log = logging.getLogger(__name__)

#: Model terms, in the order of the fit's columns: (name, tau exponent, coefficient -> h).
TERMS = ("white_pm", "white_fm", "flicker_fm", "rw_fm")
_EXPONENTS = np.array([-2.0, -1.0, 0.0, 1.0])
#: coefficient of each term's basis tau^e per unit of its parameter (sigma_x^2, h0, h-1, h-2)
_SCALE = np.array([3.0, 0.5, 2.0 * math.log(2.0), 2.0 * math.pi**2 / 3.0])
#: A SYNC reception this many robust sigmas off its neighbours' line is dropped.
GATE_SIGMA = 4.0
#: Averaging factors m (tau = m T) grow by about this ratio.
_M_RATIO = 1.5
#: Second differences an entry needs to enter the fit.
_MIN_PAIRS = 8
#: The fit treats its entries as independent, but overlapping Allan variances at neighbouring
#: tau share most of their data: a Monte Carlo over 40 seeds (4 TCXO anchors, 60-150 s)
#: found the fit's errors 1.3-1.6x too small for h-2; reported errors are scaled by this.
_SE_INFLATION = 1.6
#: Refine the Allan fit by the Whittle likelihood of every SYNC (:mod:`workbench.clocks.whittle`).
REFINE = True
#: The Whittle stage fills lost SYNCs by interpolation, which flattens the stamps' noise there:
#: a column that lost more than this share keeps its Allan figures (20 % loss cost a quarter
#: of the stamps' variance).
MAX_FILLED = 0.05
#: One-sided confidence level of each Allan point's chi-square limit behind a reported bound.
BOUND_LEVEL = 0.95
#: Chi-square quantiles up to this many degrees of freedom are summed exactly
#: (:func:`chi2_quantile`); above, a closed form.
_SERIES_DOF = 30.0
#: Relative jitter of SYNC TX times on the SYNC grid that still counts as periodic.
_GRID_TOL = 0.05


@dataclass(frozen=True, slots=True)
class NoiseFigure:
    """One identified coefficient: the value, or an upper bound; its standard error (NaN: none)."""

    value: float
    upper_bound: bool
    se: float

    def text(self, fmt: str = "{:.2g}") -> str:
        """Return the figure as text, ``< bound`` for an upper bound."""
        return ("< " if self.upper_bound else "") + fmt.format(self.value)


@dataclass(frozen=True, slots=True)
class ClockNoise:
    """Identified noise of one clock (an anchor column's own, or the sync node's common part).

    ``sigma_ts_ps``: the white phase-noise floor (one RX stamp); ``h0``, ``hm1``, ``hm2``:
    white, flicker and random-walk FM coefficients; ``identified`` False when the column had
    too few SYNCs and the caller's preset stands in (the figures are then NaN).
    ``model`` (sigma_x^2 s^2, h0, h-1, h-2): the values a filter should use, the fit where a
    term is resolved and the fit plus one standard error where it is only bounded.
    """

    anchor: str
    column: int
    n_syncs: int
    identified: bool
    sigma_ts_ps: NoiseFigure
    h0: NoiseFigure
    hm1: NoiseFigure
    hm2: NoiseFigure
    model: tuple[float, float, float, float] = (math.nan,) * 4

    def adev(self, tau_s: np.ndarray | float, stamps: bool = True) -> np.ndarray:
        """Return the Allan deviation of :attr:`model` at ``tau_s``; the oscillator alone
        (without the stamps' white phase noise) when ``stamps`` is False."""
        theta = np.array(self.model)
        if not stamps:
            theta[0] = 0.0
        return np.sqrt(model_avar(np.asarray(tau_s, dtype=float), theta))


@dataclass(frozen=True)
class ClockIdentification:
    """Per clock column its own noise, the sync node's common noise, and the Allan points.

    ``allan`` columns: anchor, column, tau_s, adev (measured, relative to the sync node),
    adev_model (own + common fit), adev_own (own fit), n_pairs.
    """

    columns: tuple[ClockNoise, ...]
    common: ClockNoise | None
    sync_period_s: float
    allan: pd.DataFrame


def model_avar(tau_s: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Return the Allan variance (...,) of parameters ``theta`` (..., 4) at ``tau_s``."""
    basis = _SCALE * tau_s[..., None] ** _EXPONENTS
    return np.sum(basis * theta, axis=-1)


def sync_grid(t_tx_ticks: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Return (grid index (n,), period s) of the SYNC TX times, or None if they are not periodic."""
    t_s = (t_tx_ticks - t_tx_ticks[0]) * TICK_S
    if len(t_s) < 3:
        return None
    period = float(np.median(np.diff(t_s)))
    if period <= 0:
        return None
    idx = t_s / period
    grid = np.rint(idx).astype(np.int64)
    if np.max(np.abs(idx - grid)) > _GRID_TOL or np.any(np.diff(grid) <= 0):
        return None
    return grid, period


def gridded_phase_s(syncs: SyncTable, grid: np.ndarray) -> np.ndarray:
    """Return (N, K) phase x = measured offset, seconds, on the SYNC grid (NaN: not heard)."""
    x = np.full((int(grid[-1]) + 1, syncs.n_anchors), np.nan)
    for c in range(syncs.n_anchors):  # a column at a time: no (N, K) temporaries
        off = syncs.rx_ticks[:, c] - (syncs.t_tx_ticks + syncs.zeta_ticks[c])
        heard = np.flatnonzero(~np.isnan(off))
        x[grid, c] = (off - (off[heard[0]] if len(heard) else 0.0)) * TICK_S
    return x


def reject_outliers(x: np.ndarray, passes: int = 3) -> np.ndarray:
    """Return ``x`` (N, K) with receptions off their neighbours by > GATE_SIGMA set NaN.

    A sample is compared with the mean of its two neighbours, or where one is missing with
    the line through the two on the other side, in that predictor's robust sigma (1.4826
    MAD). Only the worst sample of a neighbourhood goes per pass: an outlier pulls its
    neighbours' residuals by half its own, and they must not go with it. Each column is
    gated on its own (its temporaries are of one column).
    """
    x = x.copy()
    for c in range(x.shape[1]):
        x[:, c : c + 1] = _gated_column(x[:, c : c + 1], passes)
    return x


def _gated_column(x: np.ndarray, passes: int) -> np.ndarray:
    """Return the column ``x`` (N, 1) of :func:`reject_outliers`, gated."""
    x = x.copy()
    for _ in range(passes):
        pad = np.pad(x, ((2, 2), (0, 0)), constant_values=np.nan)
        prev2, prev1, nxt1, nxt2 = pad[:-4], pad[1:-3], pad[3:-1], pad[4:]
        z = np.full(x.shape, np.nan)
        for pred in (2.0 * nxt1 - nxt2, 2.0 * prev1 - prev2, (prev1 + nxt1) / 2.0):
            r = x - pred
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # a column never heard
                med = np.nanmedian(r, axis=0)
                scale = 1.4826 * np.nanmedian(np.abs(r - med), axis=0)
                zr = np.abs(r - med) / np.where(scale > 0, scale, np.inf)
            z = np.where(np.isnan(zr), z, zr)  # the later (better) predictor wins
        zz = np.nan_to_num(z, nan=0.0)
        zp = np.pad(zz, ((1, 1), (0, 0)))
        bad = (zz > GATE_SIGMA) & (zz >= zp[:-2]) & (zz >= zp[2:])
        if not bad.any():
            break
        x[bad] = np.nan
    return x


def averaging_factors(n: int) -> np.ndarray:
    """Return the averaging factors m (about 1.5x apart) for a series of n grid points."""
    m_max = max(1, n // 5)
    count = int(math.log(m_max) / math.log(_M_RATIO)) + 1 if m_max > 1 else 1
    return np.unique(np.rint(_M_RATIO ** np.arange(count + 1)).astype(np.int64).clip(1, m_max))


def allan_covariances(x: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (tau_s (M,), C (M, K, K), n_pairs (M, K, K)): gap-aware Allan covariances of x."""
    ms = averaging_factors(len(x))
    k = x.shape[1]
    cov, count = np.full((len(ms), k, k), np.nan), np.zeros((len(ms), k, k))
    for j, m in enumerate(ms):
        d0 = x[2 * m :] - 2.0 * x[m:-m]
        d0 += x[: -2 * m]
        ok = ~np.isnan(d0)
        d0[~ok] = 0.0
        n = _pair_counts(ok)
        tau = m * period_s
        with np.errstate(all="ignore"):
            cov[j] = (d0.T @ d0) / n / (2.0 * tau * tau)
        count[j] = n
    return ms * period_s, cov, count


def _pair_counts(ok: np.ndarray, rows: int = 1 << 14) -> np.ndarray:
    """Return (K, K) the rows of ``ok`` (n, K) bool where both columns are True (integers in
    float, so that summing them by blocks of ``rows`` is exact)."""
    n = np.zeros((ok.shape[1], ok.shape[1]))
    for lo in range(0, len(ok), rows):
        b = ok[lo : lo + rows].astype(float)
        n += b.T @ b
    return n


def _edf(n_pairs: np.ndarray, m: np.ndarray, shares: np.ndarray) -> np.ndarray:
    """Return equivalent degrees of freedom of overlapping Allan variances (Howe's forms).

    ``n_pairs`` (...,) second differences, ``m`` (...,) averaging factors, ``shares``
    (..., 4) the fraction of the variance from each term; the terms' edfs are mixed as
    1 / edf = sum share / edf_term.
    """
    n = n_pairs + 2.0 * m
    wpm = (n + 1.0) * (n - 2.0 * m) / (2.0 * (n - m))
    wfm = (3.0 * (n - 1.0) / (2.0 * m) - 2.0 * (n - 2.0) / n) * 4.0 * m * m / (4.0 * m * m + 5.0)
    ffm = np.where(
        m == 1, 2.0 * (n - 2.0) ** 2 / (2.3 * n - 4.9), 5.0 * n * n / (4.0 * m * (n + 3 * m))
    )
    rwfm = (n - 2.0) / m * ((n - 1.0) ** 2 - 3.0 * m * (n - 1.0) + 4.0 * m * m) / (n - 3.0) ** 2
    each = np.stack([wpm, wfm, ffm, rwfm], axis=-1).clip(min=1.0)
    return 1.0 / np.sum(shares / each, axis=-1)


@dataclass(frozen=True)
class _Entries:
    """The fit's data: one row per (tau, a, b) with enough pairs."""

    tau_s: np.ndarray
    m: np.ndarray
    a: np.ndarray
    b: np.ndarray
    value: np.ndarray
    n_pairs: np.ndarray


def _entries(tau_s: np.ndarray, cov: np.ndarray, count: np.ndarray, period_s: float) -> _Entries:
    j, a, b = np.nonzero((count >= _MIN_PAIRS) & np.triu(np.ones(cov.shape[1:], bool)))
    return _Entries(tau_s[j], np.rint(tau_s[j] / period_s), a, b, cov[j, a, b], count[j, a, b])


def _design(e: _Entries, k: int, with_common: bool) -> np.ndarray:
    """Return the design matrix (rows, 4 (k + common)): own terms on the diagonal, common on all."""
    basis = _SCALE * e.tau_s[:, None] ** _EXPONENTS
    cols = 4 * (k + (1 if with_common else 0))
    a_mat = np.zeros((len(e.value), cols))
    diag = np.flatnonzero(e.a == e.b)
    for t in range(4):
        a_mat[diag, 4 * e.a[diag] + t] = basis[diag, t]
        if with_common:
            a_mat[:, 4 * k + t] = basis[:, t]
    return a_mat


def _entry_sigma(e: _Entries, theta: np.ndarray, k: int, with_common: bool) -> np.ndarray:
    """Return each entry's standard deviation under the model ``theta``."""
    basis = _SCALE * e.tau_s[:, None] ** _EXPONENTS
    own = theta[: 4 * k].reshape(k, 4)
    common = theta[4 * k :] if with_common else np.zeros(4)
    terms_a, terms_b = basis * (own[e.a] + common), basis * (own[e.b] + common)
    maa, mbb = terms_a.sum(axis=1), terms_b.sum(axis=1)
    mab = np.where(e.a == e.b, maa, (basis * common).sum(axis=1))
    tiny = 1e-300
    shares = (
        terms_a / np.maximum(maa, tiny)[:, None] + terms_b / np.maximum(mbb, tiny)[:, None]
    ) / 2
    edf = _edf(e.n_pairs, e.m, shares)
    return np.sqrt(np.maximum((maa * mbb + mab * mab) / edf, tiny))


def _fit(
    e: _Entries, k: int, with_common: bool, keep: np.ndarray | None = None, iterations: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """Return (theta (4 (k + common),), standard errors): the iterated weighted NNLS fit.

    ``keep`` (bool per parameter) leaves terms out of the model (their theta is 0).
    """
    a_mat = _design(e, k, with_common)
    if keep is not None:
        a_mat = a_mat * keep
    sigma = np.maximum(np.abs(e.value), 1e-40)  # start: every entry known to 100 %
    theta = np.zeros(a_mat.shape[1])
    for _ in range(iterations):
        w = 1.0 / sigma
        theta, _ = nnls(a_mat * w[:, None], e.value * w, maxiter=50 * a_mat.shape[1])
        sigma = _entry_sigma(e, theta, k, with_common)
    # standard errors of the unconstrained weighted least squares over the terms in the
    # model (a term the fit put at zero still gets one: it sets that term's upper bound)
    aw = a_mat / sigma[:, None]
    used = np.any(aw != 0, axis=0)
    se = np.full(len(theta), np.nan)
    cov = np.linalg.pinv(aw[:, used].T @ aw[:, used])
    se[used] = _SE_INFLATION * np.sqrt(np.maximum(np.diag(cov), 0.0))
    return theta, se


def _fit_selecting_flicker(
    e: _Entries, k: int, with_common: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (theta, se, terms kept): flicker FM kept only where it is identifiable.

    Flicker is nearly collinear with white and random-walk FM over a few decades of tau;
    fitted where it is not resolved it inflates the others' errors or takes their place. A
    clock keeps it where the model with it fits that clock's variances better by more than
    a 3-sigma chi-square step (9) than the model without, and it dominates the Allan
    variance at some tau of the log.
    """
    blocks = k + (1 if with_common else 0)
    flick = np.arange(blocks) * 4 + 2
    keep = np.ones(4 * blocks, dtype=bool)
    keep[flick] = False
    theta_n, se_n = _fit(e, k, with_common, keep)
    theta_f, se_f = _fit(e, k, with_common)
    sigma = _entry_sigma(e, theta_n, k, with_common)
    a_mat = _design(e, k, with_common)
    r_n = ((e.value - a_mat @ theta_n) / sigma) ** 2
    r_f = ((e.value - a_mat @ theta_f) / sigma) ** 2
    taus = np.unique(e.tau_s)
    chosen = np.zeros(blocks, dtype=bool)
    for b in range(blocks):
        rows = (e.a == e.b) & (e.a == b) if b < k else (e.a != e.b)
        model = _SCALE * taus[:, None] ** _EXPONENTS * theta_f[4 * b : 4 * b + 4]
        share = model[:, 2] / np.maximum(model.sum(axis=1), 1e-300)
        chosen[b] = r_n[rows].sum() - r_f[rows].sum() > 9.0 and bool(np.any(share > 0.5))
    if chosen.all():
        return theta_f, se_f, np.ones(4 * blocks, dtype=bool)
    keep[flick[chosen]] = True
    theta, se = _fit(e, k, with_common, keep) if chosen.any() else (theta_n, se_n)
    se = se.copy()
    se[flick[~chosen]] = se_f[flick[~chosen]]  # the bound of a dropped term: the full model's
    return theta, se, keep


def chi2_quantile(p: float, dof: np.ndarray) -> np.ndarray:
    """Return the chi-square quantiles (J,) of probability ``p`` at ``dof`` (J,) degrees of freedom.

    Up to :data:`_SERIES_DOF`, bisection on the regularised lower incomplete gamma
    P(dof / 2, x / 2), summed as its series; above, Wilson and Hilferty's cube-root normal
    form (there within 1.2e-4 of the exact 5 % quantile).
    numpy only, so that a summary that identifies clocks does not import scipy (a third of
    ``uwb-log info``'s time).
    """
    dof = np.asarray(dof, dtype=float)
    z = _normal_quantile(p)
    c = 2.0 / (9.0 * dof)
    out = dof * (1.0 - c + z * np.sqrt(c)) ** 3
    small = dof <= _SERIES_DOF
    if small.any():
        out[small] = 2.0 * _gamma_quantile(p, dof[small] / 2.0)
    return out


def _gamma_quantile(p: float, a: np.ndarray) -> np.ndarray:
    """Return x (J,) with P(a, x) = p, the regularised lower incomplete gamma, by bisection."""
    a = a[:, None]
    lg = np.array([math.lgamma(v + 1.0) for v in a[:, 0]])[:, None]
    lo, hi = np.zeros_like(a), a + 12.0 * np.sqrt(a) + 12.0
    k = np.arange(int(3.0 * hi.max()) + 60)
    log_den = np.cumsum(np.where(k > 0, np.log(a + k), 0.0), axis=1)  # (a + 1) ... (a + k)
    for _ in range(60):
        x = (lo + hi) / 2.0
        terms = k * np.log(x) - log_den
        top = terms.max(axis=1, keepdims=True)
        log_s = top + np.log(np.exp(terms - top).sum(axis=1, keepdims=True))
        below = a * np.log(x) - x - lg + log_s < math.log(p)
        lo, hi = np.where(below, x, lo), np.where(below, hi, x)
    return ((lo + hi) / 2.0)[:, 0]


def _normal_quantile(p: float) -> float:
    """Return the standard normal quantile of ``p`` (bisection on erf)."""
    lo, hi = -40.0, 40.0
    for _ in range(100):
        mid = (lo + hi) / 2.0
        lo, hi = (mid, hi) if 0.5 * math.erfc(-mid / math.sqrt(2.0)) < p else (lo, mid)
    return (lo + hi) / 2.0


def _point_limits(
    tau_s: np.ndarray, m: np.ndarray, value: np.ndarray, n_pairs: np.ndarray, mix: np.ndarray
) -> np.ndarray:
    """Return (4,) per term the largest coefficient every Allan point's chi-square limit allows.

    ``tau_s``, ``m``, ``value``, ``n_pairs`` (J,): the points of one Allan variance whose true
    value is at least that term's share (a column's own variance, or the anchors' mean series
    for the sync node); ``mix`` (4,) the fitted model of that variance. Each point's true
    variance is below value * edf / chi2_(1 - BOUND_LEVEL)(edf) with probability BOUND_LEVEL,
    with edf the smaller of the model's and the term's own (the term at its bound carries the
    point, and the smaller edf is the wider limit).
    """
    basis = _SCALE * tau_s[:, None] ** _EXPONENTS
    terms = basis * mix
    shares = terms / np.maximum(terms.sum(axis=1), 1e-300)[:, None]
    mixed = _edf(n_pairs, m, shares)
    alone = np.stack([_edf(n_pairs, m, np.eye(4)[t]) for t in range(4)], axis=1)
    edf = np.minimum(mixed[:, None], alone)  # (J, 4)
    q = chi2_quantile(1.0 - BOUND_LEVEL, edf.ravel()).reshape(edf.shape)
    top = np.maximum(value, 0.0)[:, None] * edf / q
    return np.min(top / basis, axis=0)


def _column_limits(e: _Entries, c: int, theta: np.ndarray, k: int, with_common: bool) -> np.ndarray:
    """Return (4,) the chi-square limits of column ``c``'s own terms (:func:`_point_limits`)."""
    sel = (e.a == c) & (e.b == c)
    mix = theta[4 * c : 4 * c + 4] + (theta[4 * k :] if with_common else 0.0)
    return _point_limits(e.tau_s[sel], e.m[sel], e.value[sel], e.n_pairs[sel], mix)


def _common_limits(
    x: np.ndarray, period_s: float, theta: np.ndarray, usable: np.ndarray
) -> np.ndarray:
    """Return (4,) the chi-square limits of the sync node's terms (:func:`_point_limits`).

    The sync node is in every anchor's offsets, so its Allan variance is below that of the
    anchors' mean second difference, M_s + mean(M_a) / K, a proper variance with a
    chi-square spread (a cross-covariance alone is not). The mean is over the usable anchors
    heard at each step (a rebooted anchor's columns do not overlap). Without such a point
    the limits are 0 (the fit plus two standard errors stands).
    """
    cols = np.flatnonzero(usable)
    k = x.shape[1]
    ms = averaging_factors(len(x))
    value, n_pairs = np.zeros(len(ms)), np.zeros(len(ms))
    for j, m in enumerate(ms):
        mean = _mean_second_differences(x, cols, int(m))
        n_pairs[j] = len(mean)
        value[j] = np.mean(mean**2) / (2.0 * (m * period_s) ** 2) if len(mean) else 0.0
    ok = n_pairs >= _MIN_PAIRS
    if not ok.any():
        return np.zeros(4)
    own = theta[: 4 * k].reshape(k, 4)[cols]
    mix = theta[4 * k :] + own.mean(axis=0) / len(cols)
    return _point_limits(ms[ok] * period_s, ms[ok].astype(float), value[ok], n_pairs[ok], mix)


def _mean_second_differences(x: np.ndarray, cols: np.ndarray, m: int,
                             rows: int = 1 << 14) -> np.ndarray:
    """Return the mean over ``cols`` of x's second differences at lag ``m``, at each step that
    has one (computed by blocks of ``rows`` steps: each step's mean is of its own row)."""
    out = []
    for lo in range(0, len(x) - 2 * m, rows):
        hi = min(lo + rows, len(x) - 2 * m)
        xs = x[lo : hi + 2 * m][:, cols]
        d = xs[2 * m :] - 2.0 * xs[m:-m] + xs[: -2 * m]
        heard = np.isfinite(d)
        got = heard.any(axis=1)
        out.append(np.where(heard, d, 0.0)[got].sum(axis=1) / heard[got].sum(axis=1))
    return out[0] if len(out) == 1 else np.concatenate(out) if out else np.zeros(0)


def _figures(theta: np.ndarray, se: np.ndarray, envelope: np.ndarray) -> list[NoiseFigure]:
    """Return the four NoiseFigures: values where significant (> 2 se), else upper bounds.

    The bound is the envelope of the measured points' chi-square limits
    (:func:`_point_limits`), which holds whatever the other terms are; the fit's own error
    would understate it where terms trade off (flicker against random-walk FM on a short
    column), and a Gaussian error on a point understates the upper tail of a variance with
    few degrees of freedom (the longest tau).
    """
    out = []
    for t in range(4):
        if np.isfinite(se[t]) and theta[t] > 2.0 * se[t]:
            out.append(NoiseFigure(float(theta[t]), False, float(se[t])))
        else:
            bound = max(envelope[t], theta[t] + 2.0 * np.nan_to_num(se[t]))
            out.append(NoiseFigure(float(bound), True, float(se[t])))
    return out


def _noise(
    anchor: str, column: int, n: int, theta: np.ndarray, se: np.ndarray, envelope: np.ndarray
) -> ClockNoise:
    """Return a ClockNoise of one block of the fit (white PM as one stamp's sigma, ps)."""
    figs = _figures(theta, se, envelope)
    wpm = figs[0]
    root = math.sqrt(wpm.value)
    sx = NoiseFigure(root * 1e12, wpm.upper_bound, 0.5 * wpm.se / max(root, 1e-300) * 1e12)
    m = [
        float(t if not f.upper_bound else min(t + s, f.value) if np.isfinite(s) else f.value)
        for t, s, f in zip(theta, se, figs)
    ]
    if figs[2].upper_bound:
        m[2] = 0.0  # flicker left out of the fit: the other terms carry its share
    return ClockNoise(
        anchor, column, n, True, sx, figs[1], figs[2], figs[3], (m[0], m[1], m[2], m[3])
    )


def _unidentified(anchor: str, column: int, n: int) -> ClockNoise:
    nan = NoiseFigure(math.nan, False, math.nan)
    return ClockNoise(anchor, column, n, False, nan, nan, nan, nan)


def identify_clocks(syncs: SyncTable, min_syncs: int = 50) -> ClockIdentification:
    """Return each clock column's own oscillator noise identified from the SYNC table.

    A column with fewer than ``min_syncs`` SYNC receptions (after the outlier gate) is not
    identified (``identified`` False); the caller falls back to its preset and warns.

    A replay identifies its tables in the clock model, and the summary and the Rerun Allan
    plot ask again for the same tables: the result is kept per table content (the last
    :data:`_CACHE_SIZE` tables), so each is identified once.
    """
    key = _table_key(syncs, min_syncs)
    hit = _CACHE.pop(key, None)
    if hit is None:
        hit = _identify(syncs, min_syncs)
    _CACHE[key] = hit  # most recent last
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    return hit


#: Identifications kept by table content (:func:`identify_clocks`).
_CACHE: dict[tuple[object, ...], ClockIdentification] = {}
_CACHE_SIZE = 8


def _table_key(syncs: SyncTable, min_syncs: int) -> tuple[object, ...]:
    """Return a key of everything the identification reads from ``syncs``."""
    h = hashlib.blake2b(digest_size=16)
    for arr in (syncs.t_tx_ticks, syncs.rx_ticks, syncs.zeta_ticks):
        a = np.ascontiguousarray(arr, dtype=float)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return (syncs.anchors, h.hexdigest(), min_syncs, REFINE, MAX_FILLED)


def _identify(syncs: SyncTable, min_syncs: int) -> ClockIdentification:
    """Return the identification of :func:`identify_clocks`, computed."""
    k = syncs.n_anchors
    heard = (~np.isnan(syncs.rx_ticks)).sum(axis=0)
    grid = sync_grid(syncs.t_tx_ticks)
    if grid is None:
        cols = tuple(_unidentified(a, c, int(heard[c])) for c, a in enumerate(syncs.anchors))
        return ClockIdentification(cols, None, math.nan, _empty_allan())
    index, period = grid
    x = reject_outliers(gridded_phase_s(syncs, index))
    n_ok = (~np.isnan(x)).sum(axis=0)
    usable = n_ok >= min_syncs
    tau, cov, count = allan_covariances(x, period)
    count[:, ~usable, :] = 0
    count[:, :, ~usable] = 0
    e = _entries(tau, cov, count, period)
    with_common = bool(np.any(e.a != e.b))
    if not len(e.value):
        cols = tuple(_unidentified(a, c, int(n_ok[c])) for c, a in enumerate(syncs.anchors))
        return ClockIdentification(cols, None, period, _empty_allan())
    theta, se, keep = _fit_selecting_flicker(e, k, with_common)
    theta, se = _refine(x, period, usable, theta, se, keep, k, with_common)
    cols_out = []
    for c, name in enumerate(syncs.anchors):
        sel = (e.a == c) & (e.b == c)
        if not usable[c] or not sel.any():
            cols_out.append(_unidentified(name, c, int(n_ok[c])))
            continue
        block = slice(4 * c, 4 * c + 4)
        env = _column_limits(e, c, theta, k, with_common)
        cols_out.append(_noise(name, c, int(n_ok[c]), theta[block], se[block], env))
    common = None
    if with_common:
        env = _common_limits(x, period, theta, usable)
        common = _noise("sync", -1, int(len(index)), theta[4 * k :], se[4 * k :], env)
    allan = _allan_frame(syncs, tau, cov, count, theta, k, with_common)
    return ClockIdentification(tuple(cols_out), common, period, allan)


def _refine(
    x: np.ndarray,
    period: float,
    usable: np.ndarray,
    theta: np.ndarray,
    se: np.ndarray,
    keep: np.ndarray,
    k: int,
    with_common: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (theta, se) of the Whittle stage (:mod:`workbench.clocks.whittle`) over the usable
    columns, started from the Allan fit; a term the Allan fit left out keeps its bound's error."""
    cols = np.flatnonzero(usable & (_interior_loss(x) <= MAX_FILLED))
    if not REFINE or not len(cols) or (with_common and len(cols) < 2):
        return theta, se
    blocks = [*(range(4 * c, 4 * c + 4) for c in cols)]
    if with_common:
        blocks.append(range(4 * k, 4 * k + 4))
    idx = np.array([i for b in blocks for i in b])
    xs = x if len(cols) == x.shape[1] else x[:, cols]  # (a copy only when some are left out)
    th, s = whittle_fit(xs, period, theta[idx], keep[idx], with_common)
    out_t, out_s = theta.copy(), se.copy()
    out_t[idx] = th
    out_s[idx] = np.where(keep[idx], s, se[idx])
    return out_t, out_s


def _interior_loss(x: np.ndarray) -> np.ndarray:
    """Return (K,) each column's share of lost SYNCs between its first and last reception."""
    out = np.ones(x.shape[1])
    for c in range(x.shape[1]):
        ok = np.flatnonzero(~np.isnan(x[:, c]))
        if len(ok):
            out[c] = 1.0 - len(ok) / (ok[-1] - ok[0] + 1)
    return out


def _allan_frame(
    syncs: SyncTable,
    tau: np.ndarray,
    cov: np.ndarray,
    count: np.ndarray,
    theta: np.ndarray,
    k: int,
    with_common: bool,
) -> pd.DataFrame:
    """Return the measured and fitted Allan deviations per column per tau (long format)."""
    common = theta[4 * k :] if with_common else np.zeros(4)
    frames = []
    for c, name in enumerate(syncs.anchors):
        ok = count[:, c, c] >= _MIN_PAIRS
        if not ok.any():
            continue
        own = theta[4 * c : 4 * c + 4]
        t = tau[ok]
        frames.append(
            pd.DataFrame(
                {
                    "anchor": name,
                    "column": c,
                    "tau_s": t,
                    "adev": np.sqrt(cov[ok, c, c]),
                    "adev_model": np.sqrt(model_avar(t, own + common)),
                    "adev_own": np.sqrt(model_avar(t, own)),
                    "n_pairs": count[ok, c, c].astype(np.int64),
                }
            )
        )
    return pd.concat(frames, ignore_index=True) if frames else _empty_allan()


def _empty_allan() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "anchor": pd.Series(dtype=object),
            "column": pd.Series(dtype=np.int64),
            "tau_s": pd.Series(dtype=float),
            "adev": pd.Series(dtype=float),
            "adev_model": pd.Series(dtype=float),
            "adev_own": pd.Series(dtype=float),
            "n_pairs": pd.Series(dtype=np.int64),
        }
    )

"""Second stage of the oscillator identification: the Whittle likelihood of every SYNC.

The Allan fit (:mod:`workbench.clocks.identify`) sees the log through octave-spaced averaging
times whose points share most of their data; its weights are approximate. This stage uses
every SYNC instead. On the SYNC grid (period T) the second differences of the phase,
d2_i = x_i+2 - 2 x_i+1 + x_i, are stationary for every noise type of the model, and for each
term their spectrum per unit coefficient is known in closed form (omega in rad per sample):

* white PM (sigma_x^2):  (2 sin(omega / 2))^4;
* white FM (h0):         T (1 - cos omega);
* random-walk FM (h-2):  (2 pi^2 / 3) T^3 (2 + cos omega);
* flicker FM (h-1):      (2 sin(omega / 2))^4 pi T^2 sum_k |omega + 2 pi k|^-3 (aliased 1/f).

(The first three are the exact lag-0..2 autocovariances of the two-state model of
:func:`workbench.clocks.base.process_noise_ticks`, q1 = h0 / 2, q2 = 2 pi^2 h-2, plus white
stamps; their lag-0 value over 2 T^2 is the Allan variance of the Allan fit at tau = T.)

The K anchors' series form one vector process with spectral matrix
S(omega) = diag(own_a(omega)) + common(omega) 1 1^T: each anchor's own oscillator and stamps,
and the sync node's wander, which is in every anchor's offsets. The multivariate Whittle
log-likelihood -sum_omega [log det S + tr(S^-1 I)] over the Fourier frequencies (I the cross-
periodogram) is maximised by Fisher scoring; S is linear in the coefficients, so each step is
a generalised least squares with weights S^-1, solved non-negatively. The inverse Fisher
information is the estimate's covariance: no averaging-time overlap to correct for.

Lost SYNCs: a missing second difference is a zero in the periodogram's input; the model's
lag-h autocovariances are multiplied by the fraction of sample pairs h apart that both exist
(exact for the three short-memory terms, and for flicker's long tail approximately, with the
fraction at long lags).

Memory: the sums over frequencies are accumulated by blocks of at most :data:`_BLOCK_VALUES`
cross-periodogram values, each block's periodogram and expected spectra made from the held
Fourier transform when a step needs them; a series within one block is summed in one piece.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from workbench.clocks.nnls import nnls

#: Fisher-scoring steps from the Allan fit's start.
_ITERATIONS = 6
#: A parameter is not moved below this fraction of its start's total spectrum (keeps S proper).
_FLOOR = 1e-6
#: ... and not below this fraction of its column's own white level (a degenerate start).
_LEVEL_FLOOR = 1e-12
#: Share of a column's span tapered at each end.
_TAPER = 0.1
#: Values (frequencies x K^2) of the cross-periodogram in one block of the likelihood's sums.
#: A block's arrays take about 70 bytes per value (the expected spectra of the four terms,
#: the weights and one term's products with them): 90 MB. A series that fits in one block
#: (19,500 SYNCs of 16 anchors, 39,000 of 8: 65 minutes at 10 Hz) is summed in one piece.
_BLOCK_VALUES = 1_250_000


def term_spectra(omega: np.ndarray, period_s: float) -> np.ndarray:
    """Return (4, F) spectra of d2 per unit coefficient (white PM, h0, h-1, h-2) at ``omega``."""
    t = period_s
    s4 = (2.0 * np.sin(omega / 2.0)) ** 4
    alias = np.abs(omega + 2.0 * math.pi * -60) ** -3.0
    for k in range(-59, 61):  # a row at a time: the sum over k in order, no (121, F) array
        alias += np.abs(omega + 2.0 * math.pi * k) ** -3.0
    return np.stack(
        [
            s4,
            t * (1.0 - np.cos(omega)),
            s4 * math.pi * t * t * alias,
            (2.0 * math.pi**2 / 3.0) * t**3 * (2.0 + np.cos(omega)),
        ]
    )


def _short_lags(period_s: float) -> np.ndarray:
    """Return (4, 3) the lag-0, 1, 2 autocovariances of d2 per unit coefficient of each term."""
    grid = 2.0 * math.pi * (np.arange(1, 4097) - 0.5) / 4096.0 - math.pi  # midpoints on (-pi, pi)
    spec = term_spectra(grid, period_s)
    return np.stack([np.mean(spec * np.cos(h * grid), axis=1) for h in range(3)], axis=1)


def _mask_overlaps(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (rho (3, K, K), far (K, K)): the shares of sample pairs 0, 1, 2 apart that both
    exist in ``mask`` (n, K), and at long lags (the product of the columns' shares)."""
    n, k = mask.shape
    m = mask.astype(float)
    rho = np.empty((3, k, k))
    for h in range(3):
        r = m[h:].T @ m[: n - h] / n  # r[a, b] = mean m_a(t + h) m_b(t)
        rho[h] = (r + r.T) / 2.0
    p = m.mean(axis=0)
    return rho, np.outer(p, p)


def _masked_spectra(
    omega: np.ndarray, overlaps: tuple[np.ndarray, np.ndarray], lags: np.ndarray,
    period_s: float,
) -> np.ndarray:
    """Return (4, F, K, K): the expected cross-periodogram per unit coefficient under the mask
    (``overlaps``, :func:`_mask_overlaps`; ``lags``, :func:`_short_lags`)."""
    rho, far = overlaps
    full = term_spectra(omega, period_s)  # (4, F)
    cos = np.stack([np.ones_like(omega), 2.0 * np.cos(omega), 2.0 * np.cos(2.0 * omega)])  # (3, F)
    short = lags[:, :, None] * cos[None]  # (4, 3, F)
    rest = full - short.sum(axis=1)  # flicker's long tail (zero for the other terms)
    out = np.einsum("thf,hab->tfab", short, rho)
    for t in range(4):  # a term at a time: one (F, K, K) temporary
        out[t] += rest[t, :, None, None] * far
    return out


@dataclass(frozen=True)
class _Block:
    """One block of Fourier frequencies: its cross-periodogram (F, K, K) and the expected
    one per unit coefficient ``g`` (4, F, K, K), with ``gdiag`` (4, F, K) the diagonal's view."""

    per: np.ndarray
    g: np.ndarray
    gdiag: np.ndarray


class _Spectrum:
    """The likelihood's frequencies in blocks of at most :data:`_BLOCK_VALUES` / K^2.

    Only the Fourier transform of the series (F, K) is held; each block's periodogram and
    expected spectra are computed when asked for, except when one block covers every
    frequency (it is then kept: the same arrays as in one piece).
    """

    def __init__(self, d0: np.ndarray, weight: np.ndarray, period_s: float) -> None:
        n, k = d0.shape
        self.n, self.k, self.period_s = n, k, period_s
        self.spec = np.fft.rfft(d0, axis=0)[1 : (n + 1) // 2]  # 0 < omega < pi
        self.omega = 2.0 * math.pi * np.arange(1, len(self.spec) + 1) / n
        self.overlaps = _mask_overlaps(weight)
        self.lags = _short_lags(period_s)
        size = max(1, _BLOCK_VALUES // (k * k))
        self.bounds = [(lo, min(lo + size, len(self.spec)))
                       for lo in range(0, len(self.spec), size)]
        self._kept = self._block(*self.bounds[0]) if len(self.bounds) == 1 else None

    def _block(self, lo: int, hi: int) -> _Block:
        spec = self.spec[lo:hi]
        per = np.real(spec[:, :, None] * np.conj(spec[:, None, :])) / self.n  # (F, K, K)
        g = _masked_spectra(self.omega[lo:hi], self.overlaps, self.lags, self.period_s)
        return _Block(per, g, np.einsum("tfaa->tfa", g))

    def blocks(self) -> Iterator[_Block]:
        """Yield the blocks in frequency order."""
        if self._kept is not None:
            yield self._kept
            return
        for lo, hi in self.bounds:
            yield self._block(lo, hi)


def whittle_fit(
    x: np.ndarray, period_s: float, theta0: np.ndarray, keep: np.ndarray, with_common: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Return (theta, se) of the Whittle fit of phases ``x`` (N, K) s (NaN: not heard).

    ``theta0`` (4 (K + common),): the Allan fit's coefficients (own blocks of (sigma_x^2, h0,
    h-1, h-2) per column, then the common block), the start; ``keep`` (bool, same shape): the
    terms in the model. Every column of ``x`` must have enough second differences.
    """
    d0, weight = _tapered_differences(x)
    k = d0.shape[1]
    spectrum = _Spectrum(d0, weight, period_s)
    efficiency = _efficiency(weight, k, with_common)
    del d0, weight  # the blocks need only the transform and the mask's overlaps
    blocks = k + (1 if with_common else 0)
    keep = keep.copy()
    theta = np.where(keep, theta0, 0.0)
    scale, level = _scale_and_level(spectrum)
    for _ in range(_ITERATIONS):
        theta = _floored(theta, keep, scale, level, blocks)
        fisher, rhs = _scoring_sums(theta, spectrum, with_common)
        theta = _nonnegative_solve(fisher, rhs, keep)
    theta_w = _floored(theta, keep, scale, level, blocks)
    fisher, _ = _scoring_sums(theta_w, spectrum, with_common)
    fisher = fisher * efficiency
    se = np.full(len(theta), np.nan)
    used = keep & np.any(fisher != 0, axis=0)
    cov = np.linalg.pinv(fisher[np.ix_(used, used)])
    se[used] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return theta, se


def _scale_and_level(spectrum: _Spectrum) -> tuple[np.ndarray, np.ndarray]:
    """Return (scale (4,): each term's largest expected periodogram ordinate, the columns'
    white levels (K,), :func:`_white_level`) over every block."""
    scale = np.full(4, -np.inf)
    ratios = []
    for b in spectrum.blocks():
        scale = np.maximum(scale, [float(np.max(b.gdiag[t])) for t in range(4)])
        ratios.append(_white_ratio(b.per, b.gdiag))
        del b  # before the next block is made
    ratio = ratios[0] if len(ratios) == 1 else np.concatenate(ratios)
    return scale, np.nan_to_num(np.nanmedian(ratio, axis=0))


def _scoring_sums(
    theta: np.ndarray, spectrum: _Spectrum, with_common: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Return (Fisher information, right-hand side) of a scoring step at ``theta``, summed
    over the blocks of frequencies (:func:`_normal_equations`)."""
    fisher, rhs = None, None
    for b in spectrum.blocks():
        w = np.linalg.inv(_model(theta, b.gdiag, b.g, spectrum.k, with_common))
        f, r = _normal_equations(w, b.per, b.gdiag, b.g, spectrum.k, with_common)
        fisher, rhs = (f, r) if fisher is None or rhs is None else (fisher + f, rhs + r)
        del b, w  # before the next block is made
    assert fisher is not None and rhs is not None
    return fisher, rhs


def _tapered_differences(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (d2 (n, K) tapered, zero outside each column's span; the weights (n, K)).

    Interior lost SYNCs are filled by linear interpolation of the phase: a zero in the second
    differences would leave the undifferenced stamp noise of both sides of the gap in the
    sums (the telescoping remainder), a floor at low frequencies far above random-walk FM.
    Each column's span gets a split cosine bell (:data:`_TAPER` of it at each end) for the same
    reason at its ends.
    """
    n_x, k = x.shape
    d0, weight = np.zeros((n_x - 2, k)), np.zeros((n_x - 2, k))
    for c in range(k):
        ok = np.flatnonzero(~np.isnan(x[:, c]))
        if len(ok) < 8:
            continue
        lo, hi = ok[0], ok[-1]
        span = np.arange(lo, hi + 1)
        xc = np.interp(span, ok, x[ok, c])
        d = xc[2:] - 2.0 * xc[1:-1] + xc[:-2]
        w = _cosine_bell(len(d))
        d0[lo : lo + len(d), c] = (d - np.sum(w * d) / np.sum(w)) * w
        weight[lo : lo + len(d), c] = w
    return d0, weight


def _cosine_bell(n: int) -> np.ndarray:
    """Return the split cosine bell taper (n,): 1 in the middle, :data:`_TAPER` of n rising."""
    w = np.ones(n)
    edge = max(1, int(_TAPER * n))
    ramp = 0.5 * (1.0 - np.cos(math.pi * (np.arange(edge) + 0.5) / edge))
    w[:edge], w[n - edge :] = ramp, ramp[::-1]
    return w


def _efficiency(weight: np.ndarray, k: int, with_common: bool) -> np.ndarray:
    """Return (P, P) the factors on the Fisher information from each column's taper and span.

    A tapered periodogram's ordinates are correlated over neighbouring frequencies: its
    information is (sum w^2)^2 / (n sum w^4) of the untapered one's (also the covered share of
    the grid for a column that spans part of it).
    """
    n = len(weight)
    eff = np.sum(weight**2, axis=0) ** 2 / np.maximum(n * np.sum(weight**4, axis=0), 1e-300)
    per_param = np.repeat(eff, 4)
    if with_common:
        per_param = np.concatenate([per_param, np.full(4, float(np.mean(eff)))])
    return np.sqrt(np.outer(per_param, per_param))


def _white_ratio(per: np.ndarray, gdiag: np.ndarray) -> np.ndarray:
    """Return (F, K) each periodogram ordinate over white PM's expected one (NaN where that is 0):
    their median per column is the white-PM coefficient that explains the periodogram."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.einsum("faa->fa", per) / gdiag[0]
    return np.where(gdiag[0] > 0, ratio, np.nan)


def _floored(
    theta: np.ndarray, keep: np.ndarray, scale: np.ndarray, level: np.ndarray, blocks: int
) -> np.ndarray:
    """Return ``theta`` with each own white-PM term at least a tiny share (S stays invertible).

    The share is of the start's total spectrum, and at least :data:`_LEVEL_FLOOR` of the
    column's own white level (``level`` (K,), :func:`_white_level`): a degenerate start (an
    Allan fit that put a whole block, or everything, at zero: one of several solutions of
    equal residual) would otherwise leave S singular and the step overflowing.
    """
    k = len(level)
    th = theta.copy().reshape(blocks, 4)
    total = float(np.sum(th * scale))
    floor = _FLOOR * max(total, 1e-300) / max(scale[0], 1e-300) / blocks
    th[:k, 0] = np.maximum(th[:k, 0], np.maximum(floor, _LEVEL_FLOOR * level))
    return th.ravel() * keep


def _model(
    theta: np.ndarray, gdiag: np.ndarray, g: np.ndarray, k: int, with_common: bool
) -> np.ndarray:
    """Return S (F, K, K) of coefficients ``theta``."""
    own = theta[: 4 * k].reshape(k, 4)
    s = np.zeros(g.shape[1:])
    if with_common:
        s += np.einsum("t,tfab->fab", theta[4 * k :], g)
    idx = np.arange(k)
    s[:, idx, idx] += np.einsum("at,tfa->fa", own, gdiag)
    return s


def _normal_equations(
    w: np.ndarray, per: np.ndarray, gdiag: np.ndarray, g: np.ndarray, k: int, with_common: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Return (Fisher information, right-hand side) of the GLS step with weights ``w`` = S^-1.

    Own term (a, t): A = e_a e_a^T gdiag_t,a; common term t: A = g_t. The information entry is
    sum_omega tr(W A_i W A_j), the right-hand side sum_omega tr(W A_i W I).
    """
    w2 = w * w  # (F, K, K): W_ab^2
    # own-own: sum_f gdiag[t,f,a] gdiag[u,f,b] W_ab^2
    oo = np.einsum("tfa,fab,ufb->atbu", gdiag, w2, gdiag).reshape(4 * k, 4 * k)
    del w2  # each (F, K, K) product goes before the next is made
    wiw = w @ per @ w  # (F, K, K)
    ob = np.einsum("tfa,fa->at", gdiag, np.einsum("faa->fa", wiw)).reshape(4 * k)
    del wiw
    if not with_common:
        return oo, ob
    oc_atu, cc, cb = np.empty((k, 4, 4)), np.empty((4, 4)), np.empty(4)
    for u in range(4):  # a term at a time: (F, K, K) products, not (4, F, K, K)
        wgw = w @ g[u] @ w
        oc_atu[:, :, u] = np.einsum("tfa,fa->at", gdiag, np.einsum("faa->fa", wgw))
        cc[u] = np.einsum("fab,tfba->t", wgw, g)
        # over a view of this term repeated four times: the additions in the order of the
        # four terms' sum at once (the one-term sum adds in another order)
        cb[u] = np.einsum("tfab,fba->t", np.broadcast_to(wgw, g.shape), per)[0]
        del wgw  # before the next term's is made
    oc = oc_atu.reshape(4 * k, 4)
    fisher = np.block([[oo, oc], [oc.T, cc]])
    return fisher, np.concatenate([ob, cb])


def _nonnegative_solve(fisher: np.ndarray, rhs: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Return theta >= 0 minimising 1/2 theta^T F theta - rhs^T theta over the kept terms."""
    idx = np.flatnonzero(keep & (np.diag(fisher) > 0))
    theta = np.zeros(len(rhs))
    if not len(idx):
        return theta
    f = fisher[np.ix_(idx, idx)]
    d = np.sqrt(np.diag(f))
    fs = f / np.outer(d, d)  # scaled: the terms differ by 30 orders of magnitude
    lc = np.linalg.cholesky(fs + 1e-12 * np.eye(len(idx)))
    target = np.linalg.solve(lc, rhs[idx] / d)
    sol, _ = nnls(lc.T, target, maxiter=50 * len(idx))
    theta[idx] = sol / d
    return theta

"""Non-negative least squares for the identification's small fits, in numpy alone.

The Allan fit (:mod:`workbench.clocks.identify`) and each Whittle step
(:mod:`workbench.clocks.whittle`) solve ``min ||A x - b||, x >= 0`` with at most a few tens
of unknowns. ``scipy.optimize.nnls`` solves them too, but importing ``scipy.optimize`` costs
more than a quarter of a second, most of what ``uwb-log info`` spends beyond reading the log.

This is the active-set method of Lawson and Hanson (*Solving Least Squares Problems*, 1974,
ch. 23), the one scipy implements, with the same choices at every step. Where the answer is
unique the path does not matter; where a fit is degenerate (several solutions of equal
residual, and the likelihood stage after the Allan fit starts from the one chosen) the path
decides, and this one is scipy's up to round-off (an exact tie, two identical columns, may
go either way):

* the variable that joins the passive set is the one with the largest positive dual
  ``w = A^T (b - A x)``, none when no entry is positive (the KKT certificate);
* a candidate whose column lies in the span of the passive columns (its part orthogonal to
  them under 100 units in the last place of its part inside) is refused, and so is one whose
  new coefficient would not be positive; the next largest dual is tried;
* an infeasible passive solution moves towards it only as far as feasibility allows, and the
  coefficients that reach zero leave the passive set.

A tall problem is first reduced to its triangle (one QR: the same duals, the same
solutions). The passive columns' orthonormal basis grows by one column as a variable joins
and is factorised afresh (numpy's Householder ``qr``) when variables leave, so that round-
off cannot pile up over the steps.
"""

from __future__ import annotations

import math

import numpy as np

from workbench.model.errors import WorkbenchError


class NnlsError(WorkbenchError):
    """The active-set iteration did not finish within its step budget."""


def nnls(a: np.ndarray, b: np.ndarray, maxiter: int | None = None) -> tuple[np.ndarray, float]:
    """Return (x (n,) >= 0 minimising ||a x - b||, the residual norm ||a x - b||).

    ``a`` (m, n), ``b`` (m,), both finite; ``maxiter``: passive-set solves allowed (default
    3 n). Raises :class:`NnlsError` when they run out and ValueError on bad shapes or values.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim != 2 or b.shape != (a.shape[0],):
        raise ValueError(f"nnls needs a (m, n) and b (m,), got {a.shape} and {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("nnls needs finite a and b; fix the NaN or inf in the fit's input")
    m, n = a.shape
    budget = maxiter if maxiter else 3 * n
    a_in, b_in = a, b
    if m > n:  # the same problem on the triangle: ||a x - b||^2 = ||r x - q^T b||^2 + const
        q, r = np.linalg.qr(a)
        a, b = r, q.T @ b
    x = np.zeros(n)
    passive = _Passive.of(a, b, [])
    steps = 0
    while len(passive.cols) < min(m, n):
        j = _entering(a, b, x, passive)
        if j < 0:
            break
        passive = passive.joined(a, b, j)
        while True:  # back into the feasible region, dropping the coefficients that hit 0
            steps += 1
            if steps >= budget:
                raise NnlsError(f"nnls: no solution within {budget} passive-set steps "
                                f"({m} x {n} problem); raise maxiter")
            p = np.array(passive.cols, dtype=np.intp)
            step = _step_to_feasible(x[p], passive.z)
            if step is None:
                break
            k, alpha = step
            x[p] += alpha * (passive.z - x[p])
            x[p[k]] = 0.0  # the one that reached the boundary, exactly
            passive = _Passive.of(a, b, [i for i in passive.cols if x[i] > 0.0])
        x[:] = 0.0
        x[passive.cols] = passive.z
    return x, float(np.linalg.norm(a_in @ x - b_in))


class _Passive:
    """The passive columns, an orthonormal basis ``q`` of them (``a[:, cols] = q r``) and
    their least-squares coefficients ``z``."""

    def __init__(self, cols: list[int], q: np.ndarray, r: np.ndarray, qtb: np.ndarray) -> None:
        self.cols, self.q, self.r, self.qtb = cols, q, r, qtb
        self.z = np.linalg.solve(r, qtb) if cols else np.zeros(0)

    @classmethod
    def of(cls, a: np.ndarray, b: np.ndarray, cols: list[int]) -> _Passive:
        """Return the passive set of ``cols``, factorised afresh (Householder QR)."""
        if not cols:
            return cls(cols, np.zeros((len(b), 0)), np.zeros((0, 0)), np.zeros(0))
        q, r = np.linalg.qr(a[:, cols])
        return cls(cols, q, r, q.T @ b)

    def joined(self, a: np.ndarray, b: np.ndarray, j: int) -> _Passive:
        """Return the passive set with column ``j`` (independent of the others) added last.

        Gram-Schmidt against the basis, twice: the second pass removes what round-off left
        of the span, so the grown basis is orthonormal to round-off as a fresh one is.
        """
        inside = self.q.T @ a[:, j]
        outside = a[:, j] - self.q @ inside
        again = self.q.T @ outside
        outside -= self.q @ again
        rho = math.sqrt(outside @ outside)
        u = outside / rho
        p = len(self.cols)
        r = np.zeros((p + 1, p + 1))
        r[:p, :p], r[:p, p], r[p, p] = self.r, inside + again, rho
        return _Passive([*self.cols, j], np.column_stack([self.q, u]), r,
                        np.append(self.qtb, u @ b))


def _entering(a: np.ndarray, b: np.ndarray, x: np.ndarray, passive: _Passive) -> int:
    """Return the column that joins the passive set, -1 for none (x is then optimal).

    The candidates go in order of their dual; one is refused when its column is (to round-
    off) in the span of the passive ones or when its coefficient on joining would not be
    positive: the sign of ``outside^T b``, ``outside`` its part orthogonal to the span.
    """
    w = a.T @ (b - a @ x)
    w[passive.cols] = 0.0
    for j in np.argsort(-w, kind="stable"):
        if w[j] <= 0.0:
            break
        col = a[:, j]
        inside = passive.q.T @ col
        outside = col - passive.q @ inside
        norm_in = math.sqrt(inside @ inside)
        if math.sqrt(outside @ outside) > 100.0 * (math.ulp(norm_in) if norm_in else 0.0) \
                and outside @ b > 0.0:
            return int(j)
    return -1


def _step_to_feasible(xp: np.ndarray, z: np.ndarray) -> tuple[int, float] | None:
    """Return (the passive position that reaches zero first, the share of the way to ``z``).

    None when ``z`` is feasible, or no coefficient can move (each non-positive ``z`` sits on
    an ``xp`` of zero).
    """
    neg = z <= 0.0
    gap = xp - z
    ratio = np.full(len(z), np.inf)
    movable = neg & (gap > 0.0)
    ratio[movable] = xp[movable] / gap[movable]
    k = int(np.argmin(ratio)) if len(ratio) else 0
    return None if not len(ratio) or not np.isfinite(ratio[k]) else (k, float(ratio[k]))

"""Non-negative least squares for the identification's small fits, in numpy alone.

The Allan fit (:mod:`workbench.clocks.identify`) and each Whittle step
(:mod:`workbench.clocks.whittle`) solve ``min ||A x - b||, x >= 0`` with at most a few tens
of unknowns. ``scipy.optimize.nnls`` solves them too, but importing ``scipy.optimize`` costs
more than a quarter of a second, most of what ``uwb-log info`` spends beyond reading the log.

This is the active-set method of Lawson and Hanson (*Solving Least Squares Problems*, 1974,
ch. 23), the one scipy implements, with the same choices at every step so that it walks the
same path where the answer is not unique (a degenerate Allan fit has several solutions of
equal residual, and the likelihood stage after it starts from the one chosen):

* the variable that joins the passive set is the one with the largest positive dual
  ``w = A^T (b - A x)``, none when no entry is positive (the KKT certificate);
* a candidate whose column lies in the span of the passive columns (its part orthogonal to
  them under 100 units in the last place of its part inside) is refused, and so is one whose
  new coefficient would not be positive; the next largest dual is tried;
* an infeasible passive solution moves towards it only as far as feasibility allows, and the
  coefficients that reach zero leave the passive set.

Each passive least-squares problem is solved afresh by a Householder QR of the passive
columns (numpy's ``qr``): the problems are small, and a fresh factorisation cannot drift.
"""

from __future__ import annotations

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
    passive = _Passive(a, b, [])
    steps = 0
    while len(passive.cols) < min(m, n):
        j = _entering(a, b, x, passive)
        if j < 0:
            break
        passive = _Passive(a, b, [*passive.cols, j])
        while True:  # back into the feasible region, dropping the coefficients that hit 0
            steps += 1
            if steps >= budget:
                raise NnlsError(f"nnls: no solution within {budget} passive-set steps "
                                f"({m} x {n} problem); raise maxiter")
            p = np.array(passive.cols)
            step = _step_to_feasible(x[p], passive.z)
            if step is None:
                break
            k, alpha = step
            x[p] += alpha * (passive.z - x[p])
            x[p[k]] = 0.0  # the one that reached the boundary, exactly
            passive = _Passive(a, b, [i for i in passive.cols if x[i] > 0.0])
        x[:] = 0.0
        x[passive.cols] = passive.z
    return x, float(np.linalg.norm(a_in @ x - b_in))


class _Passive:
    """The passive columns, their orthonormal basis ``q`` and least-squares coefficients ``z``."""

    def __init__(self, a: np.ndarray, b: np.ndarray, cols: list[int]) -> None:
        self.cols = cols
        if cols:
            self.q, r = np.linalg.qr(a[:, cols])
            self.z = np.linalg.solve(r, self.q.T @ b)
        else:
            self.q, self.z = np.zeros((len(b), 0)), np.zeros(0)


def _entering(a: np.ndarray, b: np.ndarray, x: np.ndarray, passive: _Passive) -> int:
    """Return the column that joins the passive set, -1 for none (x is then optimal).

    The candidates go in order of their dual; one is refused when its column is (to round-
    off) in the span of the passive ones or when its coefficient on joining would not be
    positive: ``outside^T b / |outside|^2``, ``outside`` its part orthogonal to the span.
    """
    w = a.T @ (b - a @ x)
    w[passive.cols] = 0.0
    inside = passive.q.T @ a
    outside = a - passive.q @ inside
    norm_out = np.linalg.norm(outside, axis=0)
    norm_in = np.linalg.norm(inside, axis=0)
    independent = norm_out > 100.0 * np.where(norm_in > 0.0, np.spacing(norm_in), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        joins_positive = outside.T @ b / (norm_out * norm_out) > 0.0
    for j in np.argsort(-w, kind="stable"):
        if w[j] <= 0.0:
            break
        if independent[j] and joins_positive[j]:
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

"""Stacked 2 x 2 and 3 x 3 symmetric linear algebra in closed form.

The solvers' normal matrices are (n, d, d) with d = 2 or 3. numpy's LAPACK-backed stacked
routines pay a per-matrix overhead that dominates at these sizes; the adjugate does the
same work in a dozen elementwise operations over the whole stack (about 4x faster). It
loses accuracy as cond^2 eps, so ill-conditioned matrices (rare: near-singular geometry)
and other sizes go to numpy.
"""

from __future__ import annotations

import numpy as np


def _cofactors(a: np.ndarray) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """Return (det (n,), cofactor matrix rows) of stacked symmetric 2 x 2 or 3 x 3 ``a``."""
    if a.shape[-1] == 2:
        a00, a01, a11 = a[:, 0, 0], a[:, 0, 1], a[:, 1, 1]
        return a00 * a11 - a01 * a01, [[a11, -a01], [-a01, a00]]
    a00, a01, a02 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2]
    a11, a12, a22 = a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    return det, [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]


#: The adjugate loses about cond^2 eps; above this bound on the condition number
#: (trace^d / det >= cond) a matrix goes to LAPACK, so the closed form stays within 1e-9.
COND_MAX = 1e4


def _regular_rows(det: np.ndarray, trace: np.ndarray, d: int) -> np.ndarray:
    """Return rows whose condition number is surely below COND_MAX (and that are regular).

    For symmetric PSD a: lambda_max <= trace and lambda_min >= det / trace^(d-1), so
    cond <= trace^d / det.
    """
    with np.errstate(invalid="ignore"):
        return det * COND_MAX > trace**d


def solve_small(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return x (n, d) with a x = b for stacked symmetric PSD a (n, d, d) and b (n, d).

    A singular matrix gives a NaN or infinite row (no error): the Gauss-Newton loop refuses
    a step whose cost is not finite and raises its damping.
    """
    d = a.shape[-1]
    if d not in (2, 3):
        return _lapack_solve(a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        det, cof = _cofactors(a)
        x = np.stack([sum(c * b[:, j] for j, c in enumerate(row)) for row in cof],
                     axis=1) / det[:, None]
    hard = np.flatnonzero(~_regular_rows(det, np.trace(a, axis1=1, axis2=2), d))
    if hard.size:
        x[hard] = _lapack_solve(a[hard], b[hard])
    return x


def _lapack_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return np.linalg.solve row by row semantics: a singular row gives NaN."""
    try:
        return np.linalg.solve(a, b[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        out = np.full(b.shape, np.nan)
        for i in range(len(a)):
            try:
                out[i] = np.linalg.solve(a[i], b[i])
            except np.linalg.LinAlgError:
                pass
        return out


def inv_spd_small(a: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (inverse (n, d, d), singular (n,) bool) of stacked symmetric PSD matrices.

    A matrix is singular when its smallest eigenvalue is not above ``ratio`` times its
    largest, exactly as ``np.linalg.eigvalsh`` decides; its inverse is NaN. For d = 2, 3 the
    adjugate inverts the matrices whose condition number is surely below COND_MAX (they are
    regular for any ratio < 1 / COND_MAX); only the others go through eigvalsh and inv.
    """
    d = a.shape[-1]
    out = np.full_like(a, np.nan)
    if d in (2, 3) and ratio < 1.0 / COND_MAX:
        with np.errstate(divide="ignore", invalid="ignore"):
            det, cof = _cofactors(a)
            inv = np.stack([np.stack(row, axis=1) for row in cof], axis=1) / det[:, None, None]
        easy = _regular_rows(det, np.trace(a, axis1=1, axis2=2), d)
        out[easy] = inv[easy]
    else:
        easy = np.zeros(len(a), dtype=bool)
    hard = np.flatnonzero(~easy)
    singular = np.zeros(len(a), dtype=bool)
    if hard.size:
        eig = np.linalg.eigvalsh(a[hard])
        singular[hard] = ~(eig[:, 0] > ratio * eig[:, -1])
        ok = hard[~singular[hard]]
        out[ok] = np.linalg.inv(a[ok])
    return out, singular

"""Cramer-Rao bounds of TOA and TDoA position fixes (RADIO.md, "Cramer-Rao bound").

For TOA (ranges with a known emission time) the Fisher information is H^T R^-1 H with rows of H
the unit vectors from the anchors to the tag and R = sigma^2 I. For TDoA against a reference
anchor the rows are u_B - u_A (B = every other anchor, A = the reference) and, since every
difference shares the reference's arrival noise, R = sigma^2 (I + 1 1^T) with sigma the noise
of one arrival (time x c). The bound on the position error is sqrt(trace(FIM^-1)), metres; it
does not depend on which anchor is the reference.
"""

from __future__ import annotations

import numpy as np

from workbench.model.errors import SolverError
from workbench.solvers.fixes import anchors_array
from workbench.solvers.small import inv_spd_small


def _points(p_m: np.ndarray, dims: int) -> np.ndarray:
    p = np.asarray(p_m, dtype=float)
    if p.shape[-1:] != (3,) or not np.all(np.isfinite(p)):
        raise SolverError(f"p_m must be finite with shape (3,) or (n, 3), got {p.shape}")
    return np.atleast_2d(p)[:, :dims]


def _sigma(sigma_m: float) -> float:
    s = float(sigma_m)
    if not (np.isfinite(s) and s > 0):
        raise SolverError(f"sigma_m must be finite and > 0, got {sigma_m!r}")
    return s


def _units(anchors: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Return unit vectors (n, K, dims) from each anchor to each point."""
    diff = p[:, None, :] - anchors[None, :, :]
    dist = np.linalg.norm(diff, axis=2)
    if np.any(dist < 1e-9):
        raise SolverError("a point coincides with an anchor; the bound is undefined there")
    return diff / dist[:, :, None]


def _bound(fim: np.ndarray, scalar: bool) -> float | np.ndarray:
    """Return sqrt(trace(FIM^-1)) per point; inf where the information is singular."""
    inv, singular = inv_spd_small(fim, 1e-12)
    out = np.full(fim.shape[0], np.inf)
    out[~singular] = np.sqrt(np.trace(inv[~singular], axis1=1, axis2=2))
    return float(out[0]) if scalar else out


def crb_toa(
    anchors_m: np.ndarray, p_m: np.ndarray, sigma_m: float, dims: int
) -> float | np.ndarray:
    """Return the TOA position-error bound sqrt(trace(FIM^-1)), metres.

    anchors_m : (K, 3) m; p_m : (3,) m, or (n, 3) for n bounds at once (then (n,) is returned);
    sigma_m : 1-sigma of one range, m; dims : 2 or 3 (z ignored in 2-D).
    """
    anchors = anchors_array(anchors_m, dims)
    p = _points(p_m, dims)
    u = _units(anchors, p)
    fim = np.einsum("nki,nkj->nij", u, u) / _sigma(sigma_m) ** 2
    return _bound(fim, np.ndim(p_m) == 1)


def crb_tdoa(
    anchors_m: np.ndarray, p_m: np.ndarray, sigma_m: float, dims: int, ref: int = 0
) -> float | np.ndarray:
    """Return the TDoA position-error bound sqrt(trace(FIM^-1)), metres.

    anchors_m : (K, 3) m; p_m : (3,) m, or (n, 3) (then (n,) is returned); sigma_m : 1-sigma
    of one arrival (time x c), m; dims : 2 or 3; ref : index of the reference anchor.
    """
    anchors = anchors_array(anchors_m, dims)
    k = anchors.shape[0]
    if isinstance(ref, bool) or not isinstance(ref, (int, np.integer)) or not 0 <= ref < k:
        raise SolverError(f"ref must be an anchor index 0..{k - 1}, got {ref!r}")
    p = _points(p_m, dims)
    u = _units(anchors, p)
    others = [i for i in range(k) if i != ref]
    h = u[:, others] - u[:, ref : ref + 1]
    m = len(others)
    r_inv = (np.eye(m) - np.ones((m, m)) / (m + 1)) / _sigma(sigma_m) ** 2
    fim = np.einsum("npi,pq,nqj->nij", h, r_inv, h)
    return _bound(fim, np.ndim(p_m) == 1)


def crb_tdoa_weighted(
    anchors_m: np.ndarray, p_m: np.ndarray, sigma_m: np.ndarray, dims: int
) -> float | np.ndarray:
    """Return the TDoA position-error bound, metres, with a 1-sigma per anchor's arrival.

    anchors_m : (K, 3) m; p_m : (3,) or (n, 3) m; sigma_m : (K,) m, each anchor's arrival
    (time x c) noise, independent. TDoA is TOA with an unknown emission time: the Fisher
    information of [p, t] with rows [u_k, 1] / sigma_k, the time eliminated (Schur
    complement). With equal sigmas it equals :func:`crb_tdoa`.
    """
    anchors = anchors_array(anchors_m, dims)
    s = np.asarray(sigma_m, dtype=float)
    if s.shape != (anchors.shape[0],) or not np.all(np.isfinite(s) & (s > 0)):
        raise SolverError(f"sigma_m must be (K,) finite and > 0, got {sigma_m!r}")
    p = _points(p_m, dims)
    u = _units(anchors, p)
    w = 1.0 / s**2
    uu = np.einsum("nki,k,nkj->nij", u, w, u)
    ut = np.einsum("nki,k->ni", u, w)
    fim = uu - np.einsum("ni,nj->nij", ut, ut) / w.sum()
    return _bound(fim, np.ndim(p_m) == 1)

"""TWR position solvers on one cost: the sum of squared, noise-weighted range residuals.

    cost(p) = sum_k ((|p - a_k| - r_k) / sigma_k)^2

the paper's trilateration cost, minimized four ways (the paper's Table I): a
closed form (the circle equations differenced against one anchor: exact for
dims + 1 anchors, linear least squares beyond), Powell and BFGS through
``scipy.optimize.minimize``, and ``scipy.optimize.least_squares`` with TRF; plus
:func:`solve_batched`, a Levenberg-Marquardt over every fix of a long log at once.

Shapes: ``anchors_m`` (K, 3) metres (z ignored when dims = 2), ``ranges_m``
(n, K) metres with NaN where anchor k gave no range in fix i, ``sigma_m`` scalar
or (n, K) 1-sigma of each range, ``x0_m`` (n, 3) start points (NaN rows: the
centroid of that fix's anchors), ``bounds_m`` a (low (3,), high (3,)) box.
Every solver returns the solvers' shared :class:`FixBatch`; its covariance is
(J^T W J)^-1 at the solution, J the Jacobian of the ranges, W = diag(1 / sigma^2).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize

from workbench.model.errors import GeometryError
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus

Bounds = tuple[np.ndarray, np.ndarray]
_EPS_M = 1e-9


class Solver(enum.StrEnum):
    """The TWR solvers of the paper's Table I, and the batched path."""

    CLOSED = "closed"
    POWELL = "powell"
    BFGS = "bfgs"
    TRF = "trf"
    BATCHED = "batched"


#: Statuses of TWR fixes beyond the shared :class:`FixStatus` vocabulary.
OUT_OF_BOUNDS = "out_of_bounds"
AMBIGUOUS_MIRROR = "ambiguous_mirror"


@dataclass(frozen=True, slots=True)
class Problem:
    """Validated inputs: anchors (K, d), ranges and sigmas (n, K), mask (n, K) of valid ranges."""

    anchors: np.ndarray
    ranges: np.ndarray
    sigma: np.ndarray
    mask: np.ndarray
    dims: int


def prepare(
    anchors_m: np.ndarray, ranges_m: np.ndarray, *, dims: int, sigma_m: float | np.ndarray = 0.05
) -> Problem:
    """Return the validated :class:`Problem`; raises GeometryError naming a bad shape or value."""
    if dims not in (2, 3):
        raise GeometryError(f"dims must be 2 or 3, got {dims!r}")
    anchors = np.asarray(anchors_m, dtype=np.float64)
    if anchors.ndim != 2 or anchors.shape[1] != 3:
        raise GeometryError(f"anchors_m must have shape (K, 3), got {anchors.shape}")
    if not np.isfinite(anchors).all():
        raise GeometryError("anchors_m holds a non-finite coordinate")
    ranges = np.asarray(ranges_m, dtype=np.float64)
    if ranges.ndim == 1:
        ranges = ranges[None, :]
    if ranges.ndim != 2 or ranges.shape[1] != anchors.shape[0]:
        raise GeometryError(
            f"ranges_m must have shape (n, {anchors.shape[0]}) for {anchors.shape[0]} anchors, "
            f"got {np.shape(ranges_m)}"
        )
    if np.isinf(ranges).any():
        raise GeometryError("ranges_m holds an infinite range; use NaN for a missing one")
    sigma = np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), ranges.shape).copy()
    mask = np.isfinite(ranges)
    if (~np.isfinite(sigma[mask]) | (sigma[mask] <= 0)).any():
        raise GeometryError("sigma_m must be positive and finite for every range given")
    sigma[~mask] = 1.0
    return Problem(anchors[:, :dims].copy(), ranges, sigma, mask, dims)


def _start_points(pb: Problem, x0_m: np.ndarray | None) -> np.ndarray:
    w = pb.mask.astype(np.float64)
    counts = np.maximum(w.sum(axis=1, keepdims=True), 1.0)
    start = (w @ pb.anchors) / counts
    if x0_m is not None:
        x0 = np.asarray(x0_m, dtype=np.float64).reshape(-1, 3)[:, : pb.dims]
        if x0.shape[0] not in (1, len(start)):
            raise GeometryError(f"x0_m must have shape (n, 3) with n = {len(start)}")
        x0 = np.broadcast_to(x0, start.shape)
        given = np.isfinite(x0).all(axis=1)
        start[given] = x0[given]
    return start


def check_bounds(bounds_m: Bounds | None, dims: int) -> Bounds | None:
    """Return the box cut to ``dims`` coordinates; raises GeometryError unless low < high."""
    if bounds_m is None:
        return None
    low = np.asarray(bounds_m[0], dtype=np.float64)[:dims]
    high = np.asarray(bounds_m[1], dtype=np.float64)[:dims]
    if not (low < high).all():
        raise GeometryError(f"bounds_m low {low} must be below high {high} on every axis")
    return low, high


def range_residuals_m(p_m: np.ndarray, anchors: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Return |p - a_k| - r_k (..., K) for points p (..., d) and anchors (K, d)."""
    diff = p_m[..., None, :] - anchors
    return np.sqrt(np.einsum("...kd,...kd->...k", diff, diff)) - ranges


def range_jacobian(p_m: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Return d|p - a_k|/dp (..., K, d): unit vectors from the anchors to p."""
    diff = p_m[..., None, :] - anchors
    dist = np.sqrt(np.einsum("...kd,...kd->...k", diff, diff))[..., None]
    return diff / np.maximum(dist, _EPS_M)


def inv_small(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (inverse (n, d, d), invertible (n,)) of symmetric d x d matrices, d = 2 or 3.

    Closed-form adjugates: batched LAPACK calls cost more than the arithmetic at this size.
    A matrix counts as singular when det < 1e-12 (trace / d)^d, a condition number of
    about 1e12; its inverse is NaN.
    """
    d = m.shape[-1]
    if d == 2:
        adj = np.stack([np.stack([m[:, 1, 1], -m[:, 0, 1]], -1),
                        np.stack([-m[:, 1, 0], m[:, 0, 0]], -1)], -2)
        det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    else:
        r0, r1, r2 = m[:, 0], m[:, 1], m[:, 2]
        adj = np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], -1)
        det = np.einsum("ni,ni->n", r0, adj[:, :, 0])
    scale = (np.trace(m, axis1=1, axis2=2) / d) ** d
    ok = det > 1e-12 * np.maximum(scale, 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = adj / det[:, None, None]
    inv[~ok] = np.nan
    return inv, ok


def covariance_m2(p_m: np.ndarray, pb: Problem) -> np.ndarray:
    """Return (J^T W J)^-1 (n, d, d) at points p (n, d); NaN where the geometry is singular."""
    jac = range_jacobian(p_m, pb.anchors) * (pb.mask / pb.sigma)[..., None]
    return inv_small(np.einsum("nkd,nke->nde", jac, jac))[0]


def finish(pb: Problem, p_m: np.ndarray, status: np.ndarray) -> FixBatch:
    """Return the FixBatch of solutions p (n, d): covariance, residuals, NaN rows unless "ok".

    An "ok" row whose information matrix is singular becomes "singular_geometry".
    """
    n = len(p_m)
    status = np.asarray(status, dtype=STATUS_DTYPE).copy()
    ok = status == FixStatus.OK.value
    status[~np.isfinite(p_m).all(axis=1) & ok] = FixStatus.NO_CONVERGENCE.value
    p = np.where((status == FixStatus.OK.value)[:, None], p_m, 0.0)
    xyz = np.full((n, 3), np.nan)
    cov3 = np.full((n, 3, 3), np.nan)
    xyz[:, : pb.dims] = p
    cov3[:, : pb.dims, : pb.dims] = covariance_m2(p, pb)
    res = np.where(pb.mask, range_residuals_m(p, pb.anchors, pb.ranges), 0.0)
    n_meas = pb.mask.sum(axis=1)
    rms = np.sqrt((res**2).sum(axis=1) / np.maximum(n_meas, 1))
    singular = (status == FixStatus.OK.value) & ~np.isfinite(cov3[:, 0, 0])
    status[singular] = FixStatus.SINGULAR_GEOMETRY.value
    bad = status != FixStatus.OK.value
    xyz[bad], cov3[bad], rms[bad] = np.nan, np.nan, np.nan
    return FixBatch(xyz, cov3, rms, n_meas.astype(np.int64), status)


def _too_few(pb: Problem, min_meas: int | None) -> np.ndarray:
    need = pb.dims + 1 if min_meas is None else min_meas
    return pb.mask.sum(axis=1) < need


def solve_closed_form(
    anchors_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    dims: int = 2,
    sigma_m: float | np.ndarray = 0.05,
) -> FixBatch:
    """Return fixes from the circle (sphere) equations differenced against the first anchor.

    Subtracting r_0^2 = |p - a_0|^2 from r_k^2 = |p - a_k|^2 leaves the linear system
    2 (a_k - a_0)^T p = r_0^2 - r_k^2 + |a_k|^2 - |a_0|^2: exact with dims + 1 anchors
    (the paper's 3-anchor 2-D closed form), least squares with more. Rows sharing a
    pattern of valid anchors share one pseudo-inverse, so a long log costs a few
    matrix products.
    """
    pb = prepare(anchors_m, ranges_m, dims=dims, sigma_m=sigma_m)
    p, status = _closed_positions(pb)
    return finish(pb, p, status)


def _pattern_keys(mask: np.ndarray) -> np.ndarray:
    """Return one integer (n,) per row naming its pattern of valid anchors."""
    k = mask.shape[1]
    if k <= 62:  # bits of an int64: far faster than np.unique over rows
        return mask.astype(np.int64) @ (np.int64(1) << np.arange(k, dtype=np.int64))
    return np.unique(mask, axis=0, return_inverse=True)[1].ravel().astype(np.int64)


def _closed_positions(pb: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Return (positions (n, d), status (n,)) of the closed form, without covariances."""
    n, dims = pb.ranges.shape[0], pb.dims
    p = np.full((n, dims), np.nan)
    status = np.full(n, FixStatus.OK.value, dtype=STATUS_DTYPE)
    status[_too_few(pb, None)] = FixStatus.TOO_FEW_MEASUREMENTS.value
    key = _pattern_keys(pb.mask)
    for code in np.unique(key[status == FixStatus.OK.value]):
        rows = np.flatnonzero((key == code) & (status == FixStatus.OK.value))
        idx = np.flatnonzero(pb.mask[rows[0]])
        a = pb.anchors[idx]
        lhs = 2.0 * (a[1:] - a[0])
        if np.linalg.matrix_rank(lhs, tol=1e-9 * max(1.0, np.abs(lhs).max())) < dims:
            status[rows] = FixStatus.SINGULAR_GEOMETRY.value
            continue
        r2 = pb.ranges[np.ix_(rows, idx)] ** 2
        sq = (a**2).sum(axis=1)
        rhs = r2[:, :1] - r2[:, 1:] + (sq[1:] - sq[0])
        p[rows] = rhs @ np.linalg.pinv(lhs).T
    return p, status


def solve_one(
    solver: Solver, a: np.ndarray, r: np.ndarray, s: np.ndarray, x0: np.ndarray, bnd: Bounds | None
) -> tuple[np.ndarray, bool]:
    """Return (position (d,), converged) of one fix by a scipy solver.

    ``a`` (k, d) are the anchors with a range, ``r`` and ``s`` (k,) the ranges and sigmas,
    ``x0`` (d,) the start, ``bnd`` an optional (low (d,), high (d,)) box. BFGS is
    unconstrained: with ``bnd`` its solution is clipped into the box.
    """
    def res(p: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(p - a, axis=1) - r) / s

    def jac(p: np.ndarray) -> np.ndarray:
        return range_jacobian(p, a) / s[:, None]

    if bnd is not None:
        x0 = np.clip(x0, bnd[0], bnd[1])
    if solver is Solver.TRF:
        kw: dict[str, Any] = {} if bnd is None else {"bounds": bnd}
        out = least_squares(res, x0, jac=jac, method="trf", **kw)
        return out.x, bool(out.success)

    def cost(p: np.ndarray) -> float:
        e = res(p)
        return float(e @ e)

    def grad(p: np.ndarray) -> np.ndarray:
        return 2.0 * (jac(p).T @ res(p))

    if solver is Solver.POWELL:
        sb = None if bnd is None else list(zip(bnd[0], bnd[1]))
        # scipy's defaults (ftol 1e-4, relative): Powell stops when an iteration lowers the
        # cost by less than that fraction, within about 1e-2 sd of the minimum.
        out = minimize(cost, x0, method="Powell", bounds=sb)
    else:
        # gtol on the cost in sigma units: 1e-5 leaves the point within 1e-8 m of the minimum
        # and avoids BFGS's "precision loss" stop that a tighter gtol hits at the minimum.
        out = minimize(cost, x0, jac=grad, method="BFGS", options={"gtol": 1e-5})
        if bnd is not None:
            return np.clip(out.x, bnd[0], bnd[1]), bool(out.success)
    return out.x, bool(out.success)


def solve_iterative(
    anchors_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    solver: Solver | str = Solver.TRF,
    dims: int = 2,
    sigma_m: float | np.ndarray = 0.05,
    x0_m: np.ndarray | None = None,
    bounds_m: Bounds | None = None,
    min_meas: int | None = None,
) -> FixBatch:
    """Return fixes minimizing the cost one row at a time with scipy (Powell, BFGS or TRF).

    ``min_meas`` (default dims + 1) is the fewest ranges a row needs; two-anchor mode
    passes dims and relies on ``x0_m`` and ``bounds_m``. BFGS is unconstrained: with
    ``bounds_m`` its solution is clipped into the box.
    """
    s = Solver(solver)
    if s not in (Solver.POWELL, Solver.BFGS, Solver.TRF):
        raise GeometryError(f"solve_iterative runs powell, bfgs or trf, not {s.value!r}")
    pb = prepare(anchors_m, ranges_m, dims=dims, sigma_m=sigma_m)
    bnd = check_bounds(bounds_m, dims)
    start = _start_points(pb, x0_m)
    n = pb.ranges.shape[0]
    p = np.full((n, dims), np.nan)
    status = np.full(n, FixStatus.OK.value, dtype=STATUS_DTYPE)
    status[_too_few(pb, min_meas)] = FixStatus.TOO_FEW_MEASUREMENTS.value
    for i in np.flatnonzero(status == FixStatus.OK.value):
        m = pb.mask[i]
        x, success = solve_one(s, pb.anchors[m], pb.ranges[i, m], pb.sigma[i, m], start[i], bnd)
        p[i] = x
        if not success:
            status[i] = FixStatus.NO_CONVERGENCE.value
    return finish(pb, p, status)


def _lm_cost(p: np.ndarray, pb: Problem) -> tuple[np.ndarray, np.ndarray]:
    e = np.where(pb.mask, range_residuals_m(p, pb.anchors, pb.ranges) / pb.sigma, 0.0)
    return e, (e**2).sum(axis=1)


def _lm_step(
    p: np.ndarray, e: np.ndarray, lam: np.ndarray, pb: Problem, bnd: Bounds | None
) -> np.ndarray:
    """Return damped Gauss-Newton steps (n, d); coordinates held at a bound do not move.

    A coordinate is held when it sits on a bound and the descent direction points out of
    the box (projected Newton): its row and column of the system become the identity.
    """
    jac = range_jacobian(p, pb.anchors) * (pb.mask / pb.sigma)[..., None]
    jtj = np.einsum("nkd,nke->nde", jac, jac)
    g = np.einsum("nkd,nk->nd", jac, e)
    diag = np.diagonal(jtj, axis1=1, axis2=2)
    system = jtj + lam[:, None, None] * (np.eye(pb.dims) * (diag[:, None, :] + 1e-12))
    if bnd is not None:
        held = ((p <= bnd[0] + 1e-12) & (g > 0)) | ((p >= bnd[1] - 1e-12) & (g < 0))
        free = ~held
        system = system * (free[:, :, None] & free[:, None, :]) + np.eye(pb.dims) * held[:, None, :]
        g = np.where(held, 0.0, g)
    inv, _ = inv_small(system)
    return -np.einsum("nde,ne->nd", inv, g)


def solve_batched(
    anchors_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    dims: int = 2,
    sigma_m: float | np.ndarray = 0.05,
    x0_m: np.ndarray | None = None,
    bounds_m: Bounds | None = None,
    min_meas: int | None = None,
    max_iter: int = 50,
    tol_m: float = 1e-7,
) -> FixBatch:
    """Return fixes for every row at once by a vectorized Levenberg-Marquardt on the same cost.

    Without ``x0_m`` a row starts at its closed-form fix (or its anchors' centroid).
    Each row keeps its own damping: a step that lowers the row's cost is taken and the
    damping shrinks, otherwise the damping grows. With ``bounds_m`` the steps are
    projected into the box. Rows converge when their step is below ``tol_m``.
    """
    pb = prepare(anchors_m, ranges_m, dims=dims, sigma_m=sigma_m)
    bnd = check_bounds(bounds_m, dims)
    p = _start_points(pb, x0_m)
    if x0_m is None:  # start from the closed form where it solves: two or three steps to go
        closed, st = _closed_positions(pb)
        p = np.where((st == FixStatus.OK.value)[:, None], closed, p)
    if bnd is not None:
        p = np.clip(p, bnd[0], bnd[1])
    status = np.full(len(p), FixStatus.OK.value, dtype=STATUS_DTYPE)
    status[_too_few(pb, min_meas)] = FixStatus.TOO_FEW_MEASUREMENTS.value
    idx = np.flatnonzero(status == FixStatus.OK.value)
    lam = np.full(len(p), 1e-4)
    e, cost = _lm_cost(p, pb)
    for _ in range(max_iter):
        if idx.size == 0:
            break
        sub = _rows(pb, idx)  # only the rows still iterating: the tail costs what it is
        trial = p[idx] + _lm_step(p[idx], e[idx], lam[idx], sub, bnd)
        if bnd is not None:
            trial = np.clip(trial, bnd[0], bnd[1])
        e_t, cost_t = _lm_cost(trial, sub)
        better = cost_t <= cost[idx]
        moved = np.sqrt(((trial - p[idx]) ** 2).sum(axis=1))
        take = idx[better]
        p[take], e[take], cost[take] = trial[better], e_t[better], cost_t[better]
        lam[idx] = np.where(better, lam[idx] * 0.3, lam[idx] * 10.0)
        # A proposed move below tol_m, taken or not, means the row sits at its minimum; a
        # damping this large means no step of any size lowers the cost any more.
        idx = idx[~((moved < tol_m) | (lam[idx] > 1e10))]
    status[idx] = FixStatus.NO_CONVERGENCE.value
    return finish(pb, p, status)


def _rows(pb: Problem, sel: np.ndarray) -> Problem:
    return Problem(pb.anchors, pb.ranges[sel], pb.sigma[sel], pb.mask[sel], pb.dims)


def solve(
    anchors_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    solver: Solver | str,
    dims: int = 2,
    sigma_m: float | np.ndarray = 0.05,
    x0_m: np.ndarray | None = None,
    bounds_m: Bounds | None = None,
    min_meas: int | None = None,
) -> FixBatch:
    """Return fixes by ``solver``: one entry point over the closed form, scipy and batched paths."""
    try:
        s = Solver(solver)
    except ValueError:
        names = ", ".join(v.value for v in Solver)
        raise GeometryError(f"unknown TWR solver {solver!r}; use one of {names}") from None
    if s is Solver.CLOSED:
        return solve_closed_form(anchors_m, ranges_m, dims=dims, sigma_m=sigma_m)
    kw: dict[str, Any] = {"dims": dims, "sigma_m": sigma_m, "x0_m": x0_m, "bounds_m": bounds_m}
    if s is Solver.BATCHED:
        return solve_batched(anchors_m, ranges_m, min_meas=min_meas, **kw)
    return solve_iterative(anchors_m, ranges_m, solver=s, min_meas=min_meas, **kw)

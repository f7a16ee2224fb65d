"""Chan & Ho (1994) closed-form TDoA fixes, vectorized over a batch of epochs.

Input is one arrival "range" per anchor (arrival time x c in a time base with an unknown common
offset). Against a reference anchor x_1, with p' = p - x_1, x'_i = x_i - x_1 and range differences
r_i1 = r_i - r_1, each anchor gives an equation linear in theta = (p', r_1):

    0.5 (r_i1^2 - |x'_i|^2) = -x'_i . p' - r_i1 r_1

* K >= dims + 2 anchors: Chan & Ho's two-step weighted least squares. Step 1 solves for theta
  with weight (B Q B)^-1, B = diag(r_i), Q = cov(r_i1) = diag(s_i^2) + s_1^2 1 1^T (inverted by
  Sherman-Morrison). Step 2 uses r_1^2 = |p'|^2: it fits p'^2 (element-wise) to theta^2 with
  weight (4 B' cov(theta) B')^-1, B' = diag(theta), and takes the roots with theta's signs.
* K == dims + 1: the exact case. p' = a + b r_1 from the dims linear equations, then
  |a + b r_1|^2 = r_1^2 is a quadratic in r_1; among the roots with r_1 >= 0 the one inside the
  bounds, then with the smaller hyperbolic residual, wins.

With K >= dims + 2 the closed form is only a start: Chan & Ho's step 2 linearises around a
step 1 that is poor when the tag is near a reference anchor's degenerate directions or the
geometry is close to step 1's singular locus, and its roots take step 1's signs, which can
pick the wrong quadrant; a few fixes then land metres off. The better of the two steps'
solutions (by the weighted hyperbolic cost) is refined by Gauss-Newton on that cost
(:func:`_refine`), which is the maximum-likelihood fix the closed form approximates.

The covariance reported is the inverse of the TDoA Fisher information at the solution.
"""

from __future__ import annotations

import enum

import numpy as np

from workbench.solvers.fixes import (
    FixBatch,
    FixStatus,
    SolverError,
    anchors_array,
    empty_batch,
    finish_batch,
    normalize_bounds,
)
from workbench.solvers.small import inv_spd_small

_SINGULAR_RATIO = 1e-12


class ChanVariant(enum.StrEnum):
    """How the K >= dims + 2 case uses r_1 = |p - x_1|.

    TWO_STEP is Chan & Ho's: an unconstrained step 1, then a linearised step 2. With
    K == dims + 2 its step 1 is square and singular on a curve through the room (for four
    anchors on a rectangle, its axes), where its error grows without bound at any noise.
    CONSTRAINED solves step 1 under the constraint exactly (a Lagrange multiplier, roots of a
    polynomial) and has no such locus.
    """

    TWO_STEP = "two-step"
    CONSTRAINED = "constrained"


#: Rank-one weight matrices diag(d) - k v v^T as (d (m, M), v (m, M), k (m,)).
Rank1 = tuple[np.ndarray, np.ndarray, np.ndarray]
_FLOOR_M = 1e-9


def _q_weights(s_i: np.ndarray, s0: np.ndarray, vm: np.ndarray) -> Rank1:
    """Return (d, v, k) with Q^-1 = diag(d) - k v v^T for Q = diag(s_i^2) + s0^2 1 1^T.

    Sherman-Morrison over the used entries (d = v = 0 elsewhere); a weight matrix is kept in
    this rank-one form so that every product with it costs O(M), not O(M^2).
    """
    d = np.where(vm, 1.0 / (s_i * s_i), 0.0)
    return d, d, (s0 * s0) / (1.0 + s0 * s0 * d.sum(axis=1))


def _normal(
    g: np.ndarray, w: Rank1, h: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Return (g^T W g (m, q, q), g^T W h (m, q), zeros without h) for W = diag(d) - k v v^T."""
    d, v, k = w
    gt = g.transpose(0, 2, 1)
    gtv = np.matmul(gt, v[:, :, None])[:, :, 0]
    normal = np.matmul(gt * d[:, None, :], g) - k[:, None, None] * gtv[:, :, None] * gtv[:, None, :]
    if h is None:
        return normal, np.zeros(gtv.shape)
    vh = np.einsum("mp,mp->m", v, h)
    return normal, np.matmul(gt, (d * h)[:, :, None])[:, :, 0] - (k * vh)[:, None] * gtv


def _wls_rank1(g: np.ndarray, h: np.ndarray, w: Rank1,
               check: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Return (theta (m, q), normal (m, q, q)) of g theta = h weighted by W."""
    normal, rhs = _normal(g, w, h)
    return _solve(normal, rhs, check), normal


def _solve(a: np.ndarray, b: np.ndarray, check: bool) -> np.ndarray:
    """Return a^-1 b for stacked a (m, q, q); NaN rows where a is not finite (or, with
    ``check``, where its eigenvalue ratio is below _SINGULAR_RATIO, or it is exactly singular)."""
    good = np.all(np.isfinite(a), axis=(1, 2)) & np.all(np.isfinite(b), axis=1)
    if check and good.any():
        eig = np.linalg.eigvalsh(np.where(good[:, None, None], a, 0.0))
        good &= eig[:, 0] > _SINGULAR_RATIO * np.abs(eig[:, -1])
    out = np.full(b.shape, np.nan)
    if good.any():
        try:
            out[good] = np.linalg.solve(a[good], b[good][:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            return _solve(a, b, check=True) if not check else out
    return out


def _two_step(xr: np.ndarray, rd: np.ndarray, vm: np.ndarray, s_i: np.ndarray,
              s0: np.ndarray, box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Return p' (m, dims) by Chan & Ho's two-step WLS; NaN rows for singular geometry."""
    dims = xr.shape[2]
    g = -np.concatenate([xr, rd[:, :, None]], axis=2) * vm[:, :, None]
    h = np.where(vm, 0.5 * (rd * rd - np.einsum("mkd,mkd->mk", xr, xr)), 0.0)
    d, v, k = _q_weights(s_i, s0, vm)
    theta, _ = _wls_rank1(g, h, (d, v, k))
    dist = np.linalg.norm(theta[:, None, :dims] - xr, axis=2)
    binv = np.where(vm, 1.0 / np.maximum(dist, _FLOOR_M), 0.0)
    theta, normal1 = _wls_rank1(g, h, (d * binv * binv, v * binv, k), check=True)
    bp = np.where(theta >= 0, 1.0, -1.0) * np.maximum(np.abs(theta), _FLOOR_M)
    # Step 2: fit theta^2 = G2 z, z = p'^2, weighted by (4 B' cov(theta) B')^-1.
    w2 = 0.25 * normal1 / (bp[:, :, None] * bp[:, None, :])
    g2t_w2 = w2[:, :dims, :] + w2[:, dims:, :]
    normal2 = g2t_w2[:, :, :dims] + g2t_w2[:, :, dims:]
    z = _solve(normal2, np.matmul(g2t_w2, (theta * theta)[:, :, None])[:, :, 0], check=False)
    step2 = np.sign(theta[:, :dims]) * np.sqrt(np.maximum(z, 0.0))
    return _refine([step2, theta[:, :dims]], xr, rd, vm, (d, v, k), box)


#: Gauss-Newton refinement of the over-determined case: iterations, step halvings per iteration.
_REFINE_ITER = 12
_REFINE_HALVINGS = 6


def _hyperbolic(p: np.ndarray, xr: np.ndarray, rd: np.ndarray,
                vm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (residuals (m, M), Jacobian of the model (m, M, dims)) at p' (m, dims)."""
    diff = p[:, None, :] - xr
    dist = np.maximum(np.linalg.norm(diff, axis=2), _FLOOR_M)
    d1 = np.maximum(np.linalg.norm(p, axis=1), _FLOOR_M)
    resid = np.where(vm, rd - (dist - d1[:, None]), 0.0)
    jac = (diff / dist[:, :, None] - (p / d1[:, None])[:, None, :]) * vm[:, :, None]
    return resid, jac


def _cost(resid: np.ndarray, w: Rank1) -> np.ndarray:
    d, v, k = w
    return np.einsum("mp,mp,mp->m", resid, d, resid) - k * np.einsum("mp,mp->m", resid, v) ** 2


def _descend(p: np.ndarray, xr: np.ndarray, rd: np.ndarray, vm: np.ndarray,
             w: Rank1) -> tuple[np.ndarray, np.ndarray]:
    """Return (p' (m, dims), cost (m,)) after Gauss-Newton with step halving from ``p``."""
    ok = np.all(np.isfinite(p), axis=1)
    p = np.where(ok[:, None], p, 0.0)
    resid, jac = _hyperbolic(p, xr, rd, vm)
    cost = _cost(resid, w)
    for _ in range(_REFINE_ITER):
        normal, rhs = _normal(jac, w, resid)
        step = _solve(normal, rhs, check=True)
        step = np.where(np.isfinite(step), step, 0.0)
        scale = np.ones(len(p))
        for _ in range(_REFINE_HALVINGS):
            trial = p + scale[:, None] * step
            r_try, j_try = _hyperbolic(trial, xr, rd, vm)
            c_try = _cost(r_try, w)
            better = (c_try <= cost) & (scale > 0)
            p = np.where(better[:, None], trial, p)
            resid = np.where(better[:, None], r_try, resid)
            jac = np.where(better[:, None, None], j_try, jac)
            cost = np.where(better, c_try, cost)
            scale = np.where(better, 0.0, scale * 0.5)
            if not np.any(scale > 0):
                break
    return p, np.where(ok, cost, np.inf)


def _refine(starts: list[np.ndarray], xr: np.ndarray, rd: np.ndarray, vm: np.ndarray,
            w: Rank1, box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Return p' (m, dims): Gauss-Newton on the weighted hyperbolic cost, the best of the starts.

    The anchors' centroid is always one more start: it holds where both closed-form steps
    land in another basin of the cost. ``box`` (low, high) (m, dims), relative to the
    reference: a solution inside it beats any outside (another minimum of the cost far out
    of the room, which K = dims + 2 anchors leave possible).
    """
    n_used = np.maximum(vm.sum(axis=1), 1)[:, None]
    centroid = (xr * vm[:, :, None]).sum(axis=1) / (n_used + 1)  # the reference is at 0
    results = [_descend(p0, xr, rd, vm, w) for p0 in (*starts, centroid)]
    costs = np.stack([c for _, c in results], axis=1)
    if box is not None:
        pts = np.stack([q for q, _ in results], axis=1)
        out = np.any((pts < box[0][:, None]) | (pts > box[1][:, None]), axis=2)
        costs = np.where(out & np.isfinite(costs), costs + 1e12, costs)
    pick = np.argmin(costs, axis=1)
    p = np.stack([q for q, _ in results], axis=1)[np.arange(len(pick)), pick]
    p[~np.isfinite(costs.min(axis=1))] = np.nan
    return p


def _poly_times_linear(poly: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Return the coefficients (m, deg + 2), ascending, of poly(lam) * (lam + c)."""
    out = np.zeros((poly.shape[0], poly.shape[1] + 1))
    out[:, 1:] += poly
    out[:, :-1] += c[:, None] * poly
    return out


def _real_roots(coef: np.ndarray) -> np.ndarray:
    """Return the roots (m, deg) of polynomials with ascending coefficients; NaN where complex."""
    deg = coef.shape[1] - 1
    lead = coef[:, -1:]
    safe = np.where(np.abs(lead) > 0, lead, 1.0)
    comp = np.zeros((coef.shape[0], deg, deg))
    comp[:, 1:, :-1] = np.eye(deg - 1)
    comp[:, :, -1] = -coef[:, :-1] / safe
    roots = np.linalg.eigvals(comp)
    real = np.abs(roots.imag) <= 1e-7 * (1.0 + np.abs(roots.real))
    return np.where(real, roots.real, np.nan)


def _lagrange_polynomial(mu: np.ndarray, y: np.ndarray, s_i: np.ndarray) -> np.ndarray:
    """Return the coefficients (m, 2q - 1), ascending, of the constraint's numerator.

    That is sum_i s_i y_i^2 prod_(j != i) (lam + mu_j)^2.
    """
    m, q = mu.shape
    coef = np.zeros((m, 2 * q - 1))
    for i in range(q):
        term = (s_i[:, i] * y[:, i] ** 2)[:, None]
        for j in range(q):
            if j != i:
                term = _poly_times_linear(_poly_times_linear(term, mu[:, j]), mu[:, j])
        coef += term
    return coef


def _constrained(g: np.ndarray, h: np.ndarray, w: Rank1) -> np.ndarray:
    """Return theta (m, q) minimising |h - g theta|_W^2 subject to |theta[:-1]| = theta[-1] >= 0.

    The Lagrange condition (A + lam S) theta = b, A = g^T W g, b = g^T W h, S = diag(1.., -1),
    is solved through the eigenvectors of S A (A p = mu S p, S-orthogonal): with
    y = P^-1 S b, theta(lam) = P y / (mu + lam) and the constraint becomes
    sum_i s_i y_i^2 / (mu_i + lam)^2 = 0, s_i = p_i^T S p_i, a polynomial of degree 2 (q - 1)
    in lam. Every real root is tried; the feasible one of least cost wins. Unlike Chan & Ho's
    step 2 this needs no invertible A, so it holds where step 1 is singular.
    """
    m, q = g.shape[0], g.shape[2]
    sdiag = np.ones(q)
    sdiag[-1] = -1.0
    a, b = _normal(g, w, h)
    norm = np.abs(np.diagonal(a, axis1=1, axis2=2)).max(axis=1)[:, None]
    norm = np.where(norm > 0, norm, 1.0)
    mu, vec = np.linalg.eig(sdiag[None, :, None] * a / norm[:, :, None])
    mu, vec = mu.real, vec.real
    rhs = (sdiag * b / norm)[:, :, None]
    try:
        y = np.linalg.solve(vec, rhs)[:, :, 0]
    except np.linalg.LinAlgError:  # a defective pencil somewhere in the batch
        y = np.matmul(np.linalg.pinv(vec), rhs)[:, :, 0]
    s_i = np.einsum("mki,k,mki->mi", vec, sdiag, vec)
    lam = _real_roots(_lagrange_polynomial(mu, y, s_i))
    theta = np.einsum("mqi,mri->mrq", vec, y[:, None, :] / (mu[:, None, :] + lam[:, :, None]))
    resid = h[:, None, :] - np.einsum("mpq,mrq->mrp", g, theta)
    d, v, k = w
    cost = np.einsum("mrp,mp,mrp->mr", resid, d, resid)
    cost -= k[:, None] * np.einsum("mrp,mp->mr", resid, v) ** 2
    cost = np.where(np.isfinite(cost) & (theta[:, :, -1] >= 0), cost, np.inf)
    out = theta[np.arange(m), np.argmin(cost, axis=1)]
    out[~np.isfinite(cost.min(axis=1))] = np.nan
    return out


def _constrained_steps(xr: np.ndarray, rd: np.ndarray, vm: np.ndarray, s_i: np.ndarray,
                       s0: np.ndarray,
                       box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Return p' (m, dims) by constrained weighted least squares, weights refined once."""
    dims = xr.shape[2]
    g = -np.concatenate([xr, rd[:, :, None]], axis=2) * vm[:, :, None]
    h = np.where(vm, 0.5 * (rd * rd - np.einsum("mkd,mkd->mk", xr, xr)), 0.0)
    d, v, k = _q_weights(s_i, s0, vm)
    theta = _constrained(g, h, (d, v, k))
    dist = np.linalg.norm(theta[:, None, :dims] - xr, axis=2)
    binv = np.where(vm, 1.0 / np.maximum(dist, _FLOOR_M), 0.0)
    good = np.all(np.isfinite(theta), axis=1)
    binv[~good] = np.where(vm[~good], 1.0, 0.0)
    second = _constrained(g, h, (d * binv * binv, v * binv, k))[:, :dims]
    return _refine([second, theta[:, :dims]], xr, rd, vm, (d, v, k), box)


def _quadratic(xr: np.ndarray, rd: np.ndarray, x1: np.ndarray, low: np.ndarray,
               high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (p' (m, dims), status (m,)) for exactly dims range differences per fix."""
    m, dims = xr.shape[0], xr.shape[2]
    h = 0.5 * (rd * rd - np.einsum("mkd,mkd->mk", xr, xr))
    status = np.full(m, FixStatus.OK.value, dtype=object)
    det = np.abs(np.linalg.det(xr))
    scale = np.maximum(np.linalg.norm(xr, axis=(1, 2)), _FLOOR_M) ** dims
    sing = ~(det > 1e-9 * scale)
    status[sing] = FixStatus.SINGULAR_GEOMETRY.value
    mats = np.where(sing[:, None, None], np.eye(dims), xr)
    a = -np.linalg.solve(mats, h[:, :, None])[:, :, 0]
    b = -np.linalg.solve(mats, rd[:, :, None])[:, :, 0]
    alpha = np.einsum("md,md->m", b, b) - 1.0
    beta = np.einsum("md,md->m", a, b)
    gamma = np.einsum("md,md->m", a, a)
    # A slightly negative discriminant is noise near tangency: take the real part.
    root = np.sqrt(np.maximum(beta * beta - alpha * gamma, 0.0))
    lin = np.abs(alpha) < 1e-12
    safe = np.where(lin, 1.0, alpha)
    r1 = np.stack([(-beta + root) / safe, (-beta - root) / safe], axis=1)
    r1[lin] = (-gamma[lin] / (2.0 * np.where(beta[lin] == 0, np.inf, beta[lin])))[:, None]
    cand = a[:, None, :] + b[:, None, :] * r1[:, :, None]
    resid = rd[:, None, :] - (
        np.linalg.norm(cand[:, :, None, :] - xr[:, None, :, :], axis=3)
        - np.linalg.norm(cand, axis=2)[:, :, None]
    )
    score = np.sqrt((resid * resid).mean(axis=2))
    outside = np.any((cand + x1[:, None, :] < low) | (cand + x1[:, None, :] > high), axis=2)
    score = np.where(~(r1 >= 0) | ~np.isfinite(score), np.inf, score + outside * 1e6)
    pick = np.argmin(score, axis=1)
    no_root = ~np.isfinite(score.min(axis=1)) & ~sing
    status[no_root] = FixStatus.NO_REAL_ROOT.value
    return cand[np.arange(m), pick], status


def _fisher_cov(p: np.ndarray, x: np.ndarray, vm: np.ndarray, s_i: np.ndarray,
                s0: np.ndarray) -> np.ndarray:
    """Return the inverse TDoA Fisher information (m, dims, dims); x (m, K, dims), ref first."""
    diff = p[:, None, :] - x
    unit = diff / np.maximum(np.linalg.norm(diff, axis=2), _FLOOR_M)[:, :, None]
    jac = (unit[:, 1:] - unit[:, :1]) * vm[:, :, None]
    fim, _ = _normal(jac, _q_weights(s_i, s0, vm))
    return inv_spd_small(fim, _SINGULAR_RATIO)[0]


def _inputs(anchors_m: np.ndarray, toa_m: np.ndarray, dims: int, ref: int | None,
            sigma_m: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return validated (anchors (K, dims), toa (n, K), sigma (n, K), reference index (n,))."""
    anchors = anchors_array(anchors_m, dims)
    toa = np.asarray(toa_m, dtype=float)
    k = anchors.shape[0]
    if toa.ndim != 2 or toa.shape[1] != k:
        raise SolverError(f"toa_m must be (n, K) = (n, {k}), got shape {toa.shape}")
    try:
        sigma = np.broadcast_to(np.asarray(sigma_m, dtype=float), toa.shape)
    except ValueError:
        raise SolverError(f"sigma_m must be a scalar or broadcast to {toa.shape}") from None
    valid = np.isfinite(toa)
    if np.any(~(sigma[valid] > 0) | ~np.isfinite(sigma[valid])):
        raise SolverError("sigma_m must be finite and > 0 for every arrival used")
    if ref is None:
        ref_idx = np.argmax(valid, axis=1)
    elif isinstance(ref, bool) or not isinstance(ref, (int, np.integer)) or not 0 <= ref < k:
        raise SolverError(f"ref must be None or an anchor index 0..{k - 1}, got {ref!r}")
    else:
        ref_idx = np.full(toa.shape[0], int(ref))
    return anchors, toa, np.where(valid, sigma, 1.0), ref_idx


def _arrange(anchors: np.ndarray, toa: np.ndarray, sigma: np.ndarray,
             ref_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return per epoch (anchors (n, K, dims), toa, sigma, received (n, K - 1)), reordered with
    the reference first, then the received anchors, then the missing ones."""
    valid = np.isfinite(toa)
    cols = np.arange(toa.shape[1])[None, :]
    key = np.where(cols == ref_idx[:, None], 0, np.where(valid, 1, 2))
    perm = np.argsort(key, axis=1, kind="stable")
    return (anchors[perm], np.take_along_axis(toa, perm, axis=1),
            np.take_along_axis(sigma, perm, axis=1), np.take_along_axis(valid, perm, axis=1)[:, 1:])


def solve_tdoa_chan(
    anchors_m: np.ndarray,
    toa_m: np.ndarray,
    *,
    dims: int,
    ref: int | None = None,
    sigma_m: float | np.ndarray = 0.045,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    variant: str = "two-step",
) -> FixBatch:
    """Return the Chan & Ho closed-form fixes of n epochs.

    anchors_m : (K, 3) m; toa_m : (n, K) arrival time x c, metres, in a time base with an
    unknown common offset, NaN = not received; ref : reference anchor (None = the first one
    received in each epoch); sigma_m : scalar or (n, K) 1-sigma of each arrival, m (default:
    150 ps of timestamp noise, RADIO.md); bounds : (low (3,), high (3,)) m to choose between the
    two roots of the exact case; variant : a :class:`ChanVariant` value for K >= dims + 2.
    ``n_meas`` counts the range differences used (anchors - 1).
    """
    try:
        many = _constrained_steps if ChanVariant(variant) is ChanVariant.CONSTRAINED else _two_step
    except ValueError:
        raise SolverError(f"unknown variant {variant!r}; choose two-step or constrained") from None
    anchors, toa, sigma, ref_idx = _inputs(anchors_m, toa_m, dims, ref, sigma_m)
    low, high = normalize_bounds(bounds, dims)
    n = toa.shape[0]
    valid = np.isfinite(toa)
    x, t, s, vm = _arrange(anchors, toa, sigma, ref_idx)
    has_ref = np.take_along_axis(valid, ref_idx[:, None], axis=1)[:, 0]
    xr = x[:, 1:] - x[:, :1]
    rd = np.where(vm, t[:, 1:] - t[:, :1], 0.0)
    count = vm.sum(axis=1)
    parts = empty_batch(n)
    parts["n_meas"][:] = np.maximum(valid.sum(axis=1) - 1, 0)
    parts["status"][~has_ref & (count > 0)] = FixStatus.MISSING_REFERENCE.value
    p_rel = np.full((n, dims), np.nan)
    status = np.full(n, FixStatus.OK.value, dtype=object)
    two = has_ref & (count >= dims + 1)
    quad = has_ref & (count == dims)
    if two.any():
        box = (low[None, :] - x[two, 0], high[None, :] - x[two, 0])
        p_rel[two] = many(xr[two], rd[two], vm[two], s[two, 1:], s[two, 0], box)
    if quad.any():
        p_rel[quad], status[quad] = _quadratic(
            xr[quad, :dims], rd[quad, :dims], x[quad, 0], low, high
        )
    solved = (two | quad) & np.all(np.isfinite(p_rel), axis=1)
    status[(two | quad) & ~solved & (status == FixStatus.OK.value)] = (
        FixStatus.SINGULAR_GEOMETRY.value
    )
    _fill(parts, two | quad, p_rel + x[:, 0], x, t, vm, s, status)
    return finish_batch(parts, dims)


def _fill(parts: dict[str, np.ndarray], rows: np.ndarray, p: np.ndarray, x: np.ndarray,
          t: np.ndarray, vm: np.ndarray, s: np.ndarray, status: np.ndarray) -> None:
    """Store positions, covariances, residuals and statuses of the solved ``rows``."""
    dims = p.shape[1]
    idx = np.flatnonzero(rows & np.all(np.isfinite(p), axis=1))
    parts["status"][rows] = status[rows]
    if idx.size == 0:
        return
    dist = np.linalg.norm(p[idx, None, :] - x[idx], axis=2)
    resid = np.where(vm[idx], (t[idx, 1:] - t[idx, :1]) - (dist[:, 1:] - dist[:, :1]), 0.0)
    parts["residual_rms_m"][idx] = np.sqrt((resid * resid).sum(axis=1) / vm[idx].sum(axis=1))
    parts["xyz_m"][idx, :dims] = p[idx]
    cov = _fisher_cov(p[idx], x[idx], vm[idx], s[idx, 1:], s[idx, 0])
    parts["cov_m2"][idx, :dims, :dims] = cov
    bad = idx[~np.all(np.isfinite(cov), axis=(1, 2)) & (parts["status"][idx] == FixStatus.OK.value)]
    parts["status"][bad] = FixStatus.SINGULAR_GEOMETRY.value

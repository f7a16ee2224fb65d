"""A batch of hyperbolic (TDoA) least-squares problems: validation, whitening, model, loss.

The cost every TDoA solver here minimises, per fix, is

    0.5 * sum_i c^2 rho(e_i^2 / c^2),   e = W (ddiff - h(p)),   h_i(p) = |p - b_i| - |p - a_i|

with W the whitening of the measurement covariance R (diag(1/sigma) or L^-1 for R = L L^T),
rho the loss (linear, soft_l1, huber, as scipy.optimize.least_squares defines them) and
c = f_scale_m / sigma_typ the loss threshold in whitened units, sigma_typ being the RMS of the
measurements' standard deviations of that fix. With equal sigmas this is the robust loss of the
residuals in metres with threshold f_scale_m.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, replace

import numpy as np

from workbench.model.errors import SolverError
from workbench.solvers.fixes import anchors_array, normalize_bounds


class Loss(enum.StrEnum):
    """Robust loss of the whitened residuals (scipy.optimize.least_squares names)."""

    LINEAR = "linear"
    SOFT_L1 = "soft_l1"
    HUBER = "huber"


def parse_loss(loss: str) -> Loss:
    """Return the Loss named ``loss``; raises SolverError listing the choices."""
    try:
        return Loss(loss)
    except ValueError:
        choices = ", ".join(v.value for v in Loss)
        raise SolverError(f"unknown loss {loss!r}; choose one of {choices}") from None


def rho(z: np.ndarray, loss: Loss) -> np.ndarray:
    """Return rho(z) of the loss for z = (e / c)^2 >= 0."""
    if loss is Loss.SOFT_L1:
        return 2.0 * (np.sqrt(1.0 + z) - 1.0)
    if loss is Loss.HUBER:
        return np.where(z <= 1.0, z, 2.0 * np.sqrt(np.maximum(z, 1.0)) - 1.0)
    return z


def rho_prime(z: np.ndarray, loss: Loss) -> np.ndarray:
    """Return d rho / d z, the iteratively reweighted least-squares weight of each residual."""
    if loss is Loss.SOFT_L1:
        return 1.0 / np.sqrt(1.0 + z)
    if loss is Loss.HUBER:
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    return np.ones_like(z)


@dataclass(frozen=True)
class TdoaProblem:
    """n padded TDoA problems in ``dims`` dimensions, validated.

    anchors: (K, dims) m; pa, pb: (n, P) anchor indices (both 0 where invalid, so an unused
    entry predicts exactly 0 with a zero Jacobian row);
    ddiff: (n, P) m (0 where invalid); valid: (n, P) bool; var: (n, P) m^2 variances;
    cov: (n, P, P) m^2 or None (then R = diag(var)); x0: (n, dims) m; low, high: (dims,) m.
    """

    anchors: np.ndarray
    pa: np.ndarray
    pb: np.ndarray
    ddiff: np.ndarray
    valid: np.ndarray
    var: np.ndarray
    cov: np.ndarray | None
    x0: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @property
    def n(self) -> int:
        return int(self.pa.shape[0])

    @property
    def dims(self) -> int:
        return int(self.anchors.shape[1])

    def rows(self, idx: np.ndarray) -> TdoaProblem:
        """Return the sub-problem of rows ``idx``."""
        # the constructor, not dataclasses.replace: a Gauss-Newton call compacts its rows a
        # few times, and replace() costs more than the row copies of a small batch
        return TdoaProblem(
            anchors=self.anchors,
            pa=self.pa[idx],
            pb=self.pb[idx],
            ddiff=self.ddiff[idx],
            valid=self.valid[idx],
            var=self.var[idx],
            cov=None if self.cov is None else self.cov[idx],
            x0=self.x0[idx],
            low=self.low,
            high=self.high,
        )


def int_pairs(pair: np.ndarray, name: str, k: int) -> np.ndarray:
    """Return anchor indices (n, P) int64; raises SolverError unless 2-D integers in -1..k-1."""
    arr = np.asarray(pair)
    if arr.ndim != 2:
        raise SolverError(f"{name} must be (n, P), got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise SolverError(f"{name} must hold integer anchor indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < -1 or arr.max() >= k):
        raise SolverError(f"{name} indices must be -1 (padding) or 0..{k - 1}")
    return arr


def anchor_centroid(anchors: np.ndarray) -> np.ndarray:
    """Return the centroid (dims,) of the distinct anchor positions (read-only): a restarted
    anchor's second clock column is the same anchor, and does not pull it."""
    a = np.ascontiguousarray(anchors, dtype=float)
    return _centroid(a.shape, a.tobytes())


@functools.lru_cache(maxsize=64)
def _centroid(shape: tuple[int, ...], data: bytes) -> np.ndarray:
    """Return :func:`anchor_centroid` of the anchors ``data``: a stream solves against the
    same few anchor sets thousands of times, and the distinct rows cost 0.1 ms a call."""
    centre = np.unique(np.frombuffer(data).reshape(shape), axis=0).mean(axis=0)
    centre.flags.writeable = False
    return centre


def _start_points(x0: np.ndarray | None, anchors: np.ndarray, n: int) -> np.ndarray:
    dims = anchors.shape[1]
    start = np.tile(anchor_centroid(anchors), (n, 1))
    if x0 is None:
        return start
    x = np.asarray(x0, dtype=float)
    if x.shape not in ((n, 3), (n, dims)):
        raise SolverError(f"x0 must be (n, 3) = ({n}, 3), got shape {x.shape}")
    x = x[:, :dims]
    good = np.all(np.isfinite(x), axis=1)
    start[good] = x[good]
    return start


def _variances(
    sigma_m: float | np.ndarray, shape: tuple[int, int], valid: np.ndarray
) -> np.ndarray:
    try:
        sigma = np.broadcast_to(np.asarray(sigma_m, dtype=float), shape)
    except ValueError:
        raise SolverError(f"sigma_m must be a scalar or broadcast to {shape}") from None
    if np.any(~(sigma[valid] > 0) | ~np.isfinite(sigma[valid])):
        raise SolverError("sigma_m must be finite and > 0 for every measurement used")
    return np.where(valid, sigma, 1.0) ** 2


def _covariance(cov_meas: np.ndarray, shape: tuple[int, int], valid: np.ndarray) -> np.ndarray:
    n, p = shape
    cov = np.asarray(cov_meas, dtype=float)
    if cov.shape != (n, p, p):
        raise SolverError(f"cov_meas must be (n, P, P) = ({n}, {p}, {p}), got shape {cov.shape}")
    both = valid[:, :, None] & valid[:, None, :]
    # Entries of unused measurements are decoupled (identity) so the Cholesky factor of the
    # used block is the used block of the factor.
    out = np.where(both, cov, np.eye(p))
    if not np.all(np.isfinite(out)):
        raise SolverError("cov_meas must be finite among the measurements used")
    asym = np.abs(out - np.swapaxes(out, 1, 2)).max(initial=0.0)
    if asym > 1e-9 * np.abs(out).max(initial=0.0):
        raise SolverError("cov_meas must be symmetric")
    return out


def build_problem(
    anchors_m: np.ndarray,
    pair_a: np.ndarray,
    pair_b: np.ndarray,
    ddiff_m: np.ndarray,
    *,
    dims: int,
    sigma_m: float | np.ndarray,
    cov_meas: np.ndarray | None,
    x0: np.ndarray | None,
    bounds: tuple[np.ndarray, np.ndarray] | None,
) -> TdoaProblem:
    """Return the validated problem; raises SolverError naming the bad argument."""
    anchors = anchors_array(anchors_m, dims)
    k = anchors.shape[0]
    pa = int_pairs(pair_a, "pair_a", k)
    pb = int_pairs(pair_b, "pair_b", k)
    dd = np.asarray(ddiff_m, dtype=float)
    if pb.shape != pa.shape or dd.shape != pa.shape:
        raise SolverError(
            "pair_a, pair_b and ddiff_m must have one shape, got "
            f"{pa.shape}, {pb.shape}, {dd.shape}"
        )
    valid = (pa >= 0) & (pb >= 0) & (pa != pb) & np.isfinite(dd)
    var = _variances(sigma_m, pa.shape, valid)
    cov = None if cov_meas is None else _covariance(cov_meas, pa.shape, valid)
    low, high = normalize_bounds(bounds, dims)
    x0_arr = np.clip(_start_points(x0, anchors, pa.shape[0]), low, high)
    return TdoaProblem(
        anchors=anchors,
        pa=np.where(valid, pa, 0),
        pb=np.where(valid, pb, 0),
        ddiff=np.where(valid, dd, 0.0),
        valid=valid,
        var=var,
        cov=cov,
        x0=x0_arr,
        low=low,
        high=high,
    )


def without(prob: TdoaProblem, drop: np.ndarray, x0: np.ndarray | None = None) -> TdoaProblem:
    """Return the problem without the measurements where ``drop`` (n, P) is True.

    Their entries become unused (pa = pb = 0, ddiff = 0, decoupled in cov); ``x0`` (n, dims),
    when given, replaces the start points of the rows that lost a measurement.
    """
    valid = prob.valid & ~drop
    pa, pb = np.where(valid, prob.pa, 0), np.where(valid, prob.pb, 0)
    cov = prob.cov
    if cov is not None:
        p = valid.shape[1]
        cov = np.where(valid[:, :, None] & valid[:, None, :], cov, np.eye(p))
    start = prob.x0
    if x0 is not None:
        start = np.where(np.asarray(drop.any(axis=1))[:, None], x0, prob.x0)
    return replace(prob, valid=valid, pa=pa, pb=pb, ddiff=np.where(valid, prob.ddiff, 0.0),
                   cov=cov, x0=start)


@dataclass(frozen=True)
class Whitener:
    """Whitening of n problems: ``w`` (n, P) for diagonal R, else ``linv`` (n, P, P) = L^-1.

    sd: (n, P) standard deviation of each measurement; scale: (n,) sigma_typ of each fix.
    Rows of unused measurements whiten to zero.
    """

    w: np.ndarray | None
    linv: np.ndarray | None
    sd: np.ndarray
    scale: np.ndarray

    def apply(self, v: np.ndarray) -> np.ndarray:
        """Return W v for v (n, P) or (n, P, d), v already zero on unused measurements."""
        if self.linv is None:
            assert self.w is not None
            return v * (self.w if v.ndim == 2 else self.w[:, :, None])
        if v.ndim == 2:
            return np.matmul(self.linv, v[:, :, None])[:, :, 0]
        return np.matmul(self.linv, v)

    def rows(self, idx: np.ndarray) -> Whitener:
        """Return the whitener of rows ``idx``."""
        return Whitener(
            w=None if self.w is None else self.w[idx],
            linv=None if self.linv is None else self.linv[idx],
            sd=self.sd[idx],
            scale=self.scale[idx],
        )


def make_whitener(prob: TdoaProblem) -> Whitener:
    """Return the whitener of the problem's used measurements; raises SolverError if R is not PD."""
    valid = prob.valid
    var = prob.var if prob.cov is None else np.diagonal(prob.cov, axis1=1, axis2=2)
    sd = np.sqrt(var)
    count = np.maximum(valid.sum(axis=1), 1)
    scale = np.sqrt(np.where(valid, var, 0.0).sum(axis=1) / count)
    scale = np.where(scale > 0, scale, 1.0)
    if prob.cov is None:
        return Whitener(w=np.where(valid, 1.0 / sd, 0.0), linv=None, sd=sd, scale=scale)
    try:
        chol = np.linalg.cholesky(prob.cov)
    except np.linalg.LinAlgError:
        bad = int(np.count_nonzero(np.linalg.eigvalsh(prob.cov)[:, 0] <= 0))
        raise SolverError(
            f"cov_meas is not positive definite over the measurements used in {bad} fix(es); "
            "pairs sharing a reference give sigma^2 (I + 1 1^T), a redundant pair set is singular"
        ) from None
    return Whitener(w=None, linv=_lower_inverse(chol), sd=sd, scale=scale)


def _lower_inverse(low: np.ndarray) -> np.ndarray:
    """Return the inverses of stacked lower-triangular matrices (n, P, P) by forward substitution.

    P vectorized steps over the whole batch: about twice as fast as a batched np.linalg.inv.
    """
    n, p, _ = low.shape
    out = np.zeros_like(low)
    for i in range(p):
        row = -np.einsum("nk,nkj->nj", low[:, i, :i], out[:, :i, :])
        row[:, i] += 1.0
        out[:, i, :] = row / low[:, i, i : i + 1]
    return out


def predict(
    anchors: np.ndarray, pa: np.ndarray, pb: np.ndarray, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return h (m, P) = |x - b| - |x - a| and its Jacobian (m, P, dims) at points x (m, dims)."""
    k, dims = anchors.shape
    diff = (x[:, None, :] - anchors[None, :, :]).reshape(-1, dims)
    dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    unit = diff / np.maximum(dist, 1e-12)[:, None]
    base = (np.arange(x.shape[0]) * k)[:, None]
    ia, ib = base + pa, base + pb
    jac = np.take(unit, ib, axis=0) - np.take(unit, ia, axis=0)
    return np.take(dist, ib) - np.take(dist, ia), jac


def whitened(
    prob: TdoaProblem, wh: Whitener, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (r, e, jw) at x (n, dims): residuals (n, P) m, whitened e = W r, jw = W dh/dx."""
    # Unused entries have pa = pb = 0 and ddiff = 0, so their residual and Jacobian rows are
    # exactly zero without masking.
    h, jac = predict(prob.anchors, prob.pa, prob.pb, x)
    r = prob.ddiff - h
    if wh.linv is None:
        return r, wh.apply(r), wh.apply(jac)
    both = wh.apply(np.concatenate([r[:, :, None], jac], axis=2))  # one stacked product
    # contiguous copies: numpy's sums and products take other code paths (other rounding) on
    # strided views, and a fix's arrays are copies once its batch is compacted; with the
    # same layout always, a fix does not depend on the batch it is solved in
    return r, np.ascontiguousarray(both[:, :, 0]), np.ascontiguousarray(both[:, :, 1:])


def robust_cost(e: np.ndarray, c: np.ndarray, loss: Loss) -> np.ndarray:
    """Return the cost (n,) 0.5 sum c^2 rho(e^2 / c^2) of whitened residuals e (n, P)."""
    if loss is Loss.LINEAR:
        return 0.5 * np.einsum("np,np->n", e, e)
    c2 = (c * c)[:, None]
    return 0.5 * (c2 * rho(e * e / c2, loss)).sum(axis=1)


def loss_weights(e: np.ndarray, c: np.ndarray, loss: Loss) -> np.ndarray:
    """Return the reweighting factors rho'(e^2 / c^2) (n, P) of whitened residuals e."""
    if loss is Loss.LINEAR:
        return np.ones_like(e)
    c2 = (c * c)[:, None]
    return rho_prime(e * e / c2, loss)


def loss_curvature(e: np.ndarray, c: np.ndarray, loss: Loss) -> np.ndarray:
    """Return the Gauss-Newton weights rho' + 2 rho'' z (n, P) of whitened residuals e.

    This is the second-order correction scipy's least_squares also applies: a residual past
    Huber's kink adds nothing to the curvature, so the iteration converges like Newton's
    instead of crawling as plain reweighting does. Floored at 1e-3 rho' to keep the damped
    normal matrix well scaled when most residuals are past the kink.
    """
    if loss is Loss.LINEAR:
        return np.ones_like(e)
    z = e * e / (c * c)[:, None]
    prime = rho_prime(z, loss)
    if loss is Loss.SOFT_L1:
        curv = (1.0 + z) ** -1.5
    else:
        curv = np.where(z <= 1.0, 1.0, 0.0)
    return np.maximum(curv, 1e-3 * prime)

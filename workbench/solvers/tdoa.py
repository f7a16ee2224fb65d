"""Hyperbolic (TDoA) position fixes: scipy TRF per fix or batched Gauss-Newton, with gating.

A batch is n fixes with up to P anchor-pair measurements each, padded:
``ddiff_m[i, j] = |p - anchors[pair_b[i, j]]| - |p - anchors[pair_a[i, j]]|`` (NaN = unused).
Both methods minimise the cost defined in :mod:`workbench.solvers.problem`, so on the same
problem they return the same point.
"""

from __future__ import annotations

import enum
import functools
import logging
from collections.abc import Callable

import numpy as np
from scipy.optimize import least_squares

from workbench.solvers.chan import solve_tdoa_chan
from workbench.solvers.crb import crb_tdoa, crb_toa
from workbench.solvers.fixes import (
    FixBatch,
    FixStatus,
    SolverError,
    anchors_array,
    empty_batch,
    finish_batch,
)
from workbench.solvers.gauss_newton import solve_gn_core
from workbench.solvers.problem import (
    Loss,
    TdoaProblem,
    Whitener,
    anchor_centroid,
    build_problem,
    int_pairs,
    loss_weights,
    make_whitener,
    parse_loss,
    whitened,
    without,
)
from workbench.solvers.small import inv_spd_small

# The contract names these here too; they live in their own modules.
__all__ = ["FixBatch", "FixStatus", "Method", "crb_tdoa", "crb_toa", "gate_physical",
           "solve_tdoa", "solve_tdoa_chan"]

log = logging.getLogger(__name__)

#: Default 1-sigma of a TDoA measurement, metres (the Loco Positioning filter's figure, RADIO.md).
DEFAULT_SIGMA_M = 0.15
#: Default robust-loss threshold, metres (two default sigmas).
DEFAULT_F_SCALE_M = 0.3
#: A normal matrix whose eigenvalue ratio is below this is singular geometry.
_SINGULAR_RATIO = 1e-12
#: A solution farther than this many anchor spans from the anchors' centroid has diverged.
_DIVERGED_SPANS = 100.0
#: A core solver: (problem, whitener, loss thresholds, loss, max_iter) -> (x, converged).
Core = Callable[[TdoaProblem, Whitener, np.ndarray, Loss, int], tuple[np.ndarray, np.ndarray]]


class Method(enum.StrEnum):
    """Iterative TDoA solver: scipy's trust-region reflective per fix, or batched Gauss-Newton."""

    TRF = "trf"
    GN = "gn"


def gate_physical(
    anchors_m: np.ndarray,
    pair_a: np.ndarray,
    pair_b: np.ndarray,
    ddiff_m: np.ndarray,
    margin_m: float = 0.0,
    *,
    dims: int = 3,
) -> np.ndarray:
    """Return a (n, P) bool mask, True where |ddiff| < baseline(a, b) + margin_m.

    A range difference at least as long as the anchors' baseline has no hyperbola (the
    triangle inequality), so it is a fault, not noise. Padding (index -1 or NaN) is False.
    ``dims`` = 2 measures baselines in the plane, as the 2-D solver sees the anchors.
    """
    anchors = anchors_array(anchors_m, dims)
    pa = int_pairs(pair_a, "pair_a", anchors.shape[0])
    pb = int_pairs(pair_b, "pair_b", anchors.shape[0])
    dd = np.asarray(ddiff_m, dtype=float)
    if pa.shape != pb.shape or dd.shape != pa.shape:
        raise SolverError(
            "pair_a, pair_b and ddiff_m must have one shape, got "
            f"{pa.shape}, {pb.shape}, {dd.shape}"
        )
    used = (pa >= 0) & (pb >= 0) & np.isfinite(dd)
    a = np.ascontiguousarray(anchors)
    base = _baselines(a.shape, a.tobytes())[np.where(used, pa, 0), np.where(used, pb, 0)]
    with np.errstate(invalid="ignore"):
        return used & (np.abs(dd) < base + margin_m)


@functools.lru_cache(maxsize=64)
def _baselines(shape: tuple[int, ...], data: bytes) -> np.ndarray:
    """Return (K, K) the distances between the anchors ``data`` (read-only): a stream gates
    against the same few anchor sets thousands of times."""
    anchors = np.frombuffer(data).reshape(shape)
    baseline_m = np.linalg.norm(anchors[:, None, :] - anchors[None, :, :], axis=-1)
    baseline_m.flags.writeable = False
    return baseline_m


def _solve_trf_core(
    prob: TdoaProblem, wh: Whitener, c: np.ndarray, loss: Loss, max_iter: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return (x (n, dims), converged (n,)): scipy least_squares (TRF), one fix at a time."""
    x_out = prob.x0.copy()
    converged = np.zeros(prob.n, dtype=bool)
    linv = wh.linv
    for i in range(prob.n):
        idx = np.flatnonzero(prob.valid[i])
        a, b = prob.anchors[prob.pa[i, idx]], prob.anchors[prob.pb[i, idx]]
        dd = prob.ddiff[i, idx]
        white = np.diag(np.asarray(wh.w)[i, idx]) if linv is None else linv[i][np.ix_(idx, idx)]

        # this fix's anchors, differences and whitening are bound now, not looked up later
        def fun(x: np.ndarray, a: np.ndarray = a, b: np.ndarray = b, dd: np.ndarray = dd,
                white: np.ndarray = white) -> np.ndarray:
            return white @ (dd - (np.linalg.norm(x - b, axis=1) - np.linalg.norm(x - a, axis=1)))

        def jac(x: np.ndarray, a: np.ndarray = a, b: np.ndarray = b,
                white: np.ndarray = white) -> np.ndarray:
            ua = (x - a) / np.maximum(np.linalg.norm(x - a, axis=1), 1e-12)[:, None]
            ub = (x - b) / np.maximum(np.linalg.norm(x - b, axis=1), 1e-12)[:, None]
            return -white @ (ub - ua)

        res = least_squares(
            fun, prob.x0[i], jac=jac, method="trf", loss=loss.value, f_scale=float(c[i]),
            bounds=(prob.low, prob.high), xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_iter,
        )
        x_out[i] = res.x
        converged[i] = res.status > 0
    return x_out, converged


def _finalize(
    prob: TdoaProblem, wh: Whitener, c: np.ndarray, loss: Loss, x: np.ndarray, conv: np.ndarray
) -> dict[str, np.ndarray]:
    """Return per-row results at the solutions x: covariance, residuals, status, scores."""
    r, e, jw = whitened(prob, wh, x)
    jr = jw * loss_weights(e, c, loss)[:, :, None]
    normal = np.matmul(jr.transpose(0, 2, 1), jw)
    cov, singular = inv_spd_small(normal, _SINGULAR_RATIO)
    n_meas = prob.valid.sum(axis=1)
    status = np.where(conv, FixStatus.OK.value, FixStatus.NO_CONVERGENCE.value)
    status = np.where(singular, FixStatus.SINGULAR_GEOMETRY.value, status)
    status = np.where(_diverged(prob.anchors, x), FixStatus.DIVERGED.value, status)
    score = np.where(prob.valid, np.abs(r) / wh.sd, -np.inf)
    return {
        "x": x,
        "cov": cov,
        "rms": np.sqrt((r * r).sum(axis=1) / np.maximum(n_meas, 1)),
        "n_meas": n_meas,
        "status": status,
        "score": score,
    }


def _diverged(anchors: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Return a (n,) mask of solutions farther than _DIVERGED_SPANS anchor spans from the anchors.

    Least squares with a measurement no point can explain (longer than its baseline) runs off
    towards infinity, where every difference tends to its baseline's projection and the cost
    keeps falling; such a "fix" is no position.
    """
    centre = anchor_centroid(anchors)
    span = max(float(np.linalg.norm(anchors.max(axis=0) - anchors.min(axis=0))), 1.0)
    return np.linalg.norm(x - centre, axis=1) > _DIVERGED_SPANS * span


def _store(parts: dict[str, np.ndarray], rows: np.ndarray, res: dict[str, np.ndarray]) -> None:
    dims = res["x"].shape[1]
    parts["xyz_m"][rows, :dims] = res["x"]
    parts["cov_m2"][rows, :dims, :dims] = res["cov"]
    parts["residual_rms_m"][rows] = res["rms"]
    parts["n_meas"][rows] = res["n_meas"]
    parts["status"][rows] = res["status"]


def _validate_options(method: str, loss: str, f_scale_m: float, max_iter: int,
                      residual_gate_sigma: float | None) -> tuple[Method, Loss]:
    try:
        meth = Method(method)
    except ValueError:
        raise SolverError(f"unknown method {method!r}; choose one of trf, gn") from None
    if not (np.isfinite(f_scale_m) and f_scale_m > 0):
        raise SolverError(f"f_scale_m must be finite and > 0, got {f_scale_m!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise SolverError(f"max_iter must be a positive integer, got {max_iter!r}")
    if residual_gate_sigma is not None and not residual_gate_sigma > 0:
        raise SolverError(f"residual_gate_sigma must be > 0, got {residual_gate_sigma!r}")
    return meth, parse_loss(loss)


def solve_tdoa(
    anchors_m: np.ndarray,
    pair_a: np.ndarray,
    pair_b: np.ndarray,
    ddiff_m: np.ndarray,
    *,
    dims: int,
    sigma_m: float | np.ndarray = DEFAULT_SIGMA_M,
    cov_meas: np.ndarray | None = None,
    x0: np.ndarray | None = None,
    method: str = "gn",
    loss: str = "linear",
    f_scale_m: float = DEFAULT_F_SCALE_M,
    max_iter: int = 100,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    residual_gate_sigma: float | None = None,
    physical_gate_margin_m: float | None = None,
) -> FixBatch:
    """Return the FixBatch of n hyperbolic least-squares fixes.

    anchors_m : (K, 3) m; pair_a, pair_b : (n, P) int anchor indices, -1 = padding;
    ddiff_m : (n, P) m, |p - b| - |p - a|, NaN = unused; sigma_m : scalar or (n, P) m;
    cov_meas : (n, P, P) m^2 replacing sigma_m (whitened by its Cholesky factor);
    x0 : (n, 3) m start points, NaN rows start at the anchors' centroid;
    method : "trf" (scipy least_squares per fix) or "gn" (batched Gauss-Newton);
    loss, f_scale_m : robust loss and its threshold in metres (see workbench.solvers.problem);
    max_iter : Gauss-Newton iterations, or TRF function evaluations, per fix;
    bounds : (low (3,), high (3,)) m box, or None;
    residual_gate_sigma : drop the measurement with the largest |residual| / sigma and re-solve
        while it exceeds this and at least dims + 1 measurements would remain, else reject the
        fix as "residual_gate"; None = off;
    physical_gate_margin_m : drop measurements failing :func:`gate_physical` first; a fix left
        with fewer than dims measurements by it is "physical_gate"; None = off.
    A solution more than 100 anchor spans from the anchors is "diverged" (least squares runs off
    to infinity when a measurement exceeds its baseline and nothing gates it).
    A fix needs at least dims measurements. The covariance is (J^T W J)^-1 at the solution, W
    the whitening of the configured noise times the robust loss weights.
    """
    meth, loss_kind = _validate_options(method, loss, f_scale_m, max_iter, residual_gate_sigma)
    prob = build_problem(anchors_m, pair_a, pair_b, ddiff_m, dims=dims, sigma_m=sigma_m,
                         cov_meas=cov_meas, x0=x0, bounds=bounds)
    gated = np.zeros(prob.valid.shape, dtype=bool)
    if physical_gate_margin_m is not None:
        dd = np.where(prob.valid, prob.ddiff, np.nan)
        gated = prob.valid & ~gate_physical(anchors_m, prob.pa, prob.pb, dd,
                                            physical_gate_margin_m, dims=dims)
        prob = without(prob, gated)
        log.debug("physical gate dropped %d measurements", int(gated.sum()))
    parts = empty_batch(prob.n)
    parts["n_meas"][:] = prob.valid.sum(axis=1)
    few = parts["n_meas"] < dims
    parts["status"][few & gated.any(axis=1)] = FixStatus.PHYSICAL_GATE.value
    core = _solve_trf_core if meth is Method.TRF else solve_gn_core
    _solve_rounds(prob, np.flatnonzero(~few), parts, core, loss_kind, f_scale_m, max_iter,
                  residual_gate_sigma)
    return finish_batch(parts, dims)


def _solve_rounds(prob: TdoaProblem, pending: np.ndarray, parts: dict[str, np.ndarray],
                  core: Core, loss: Loss, f_scale_m: float, max_iter: int,
                  gate_sigma: float | None) -> None:
    """Solve the rows ``pending`` into ``parts``; with a residual gate, drop and re-solve."""
    dims = prob.dims
    while pending.size:
        sub = prob.rows(pending)
        wh = make_whitener(sub)
        c = f_scale_m / wh.scale
        res = _finalize(sub, wh, c, loss, *core(sub, wh, c, loss, max_iter))
        _store(parts, pending, res)
        if gate_sigma is None:
            return
        worst = np.argmax(res["score"], axis=1)
        fail = (res["status"] == FixStatus.OK.value) & (res["score"].max(axis=1) > gate_sigma)
        can_drop = fail & (res["n_meas"] - 1 >= dims + 1)
        parts["status"][pending[fail & ~can_drop]] = FixStatus.RESIDUAL_GATE.value
        drop = np.zeros(prob.valid.shape, dtype=bool)
        drop[pending[can_drop], worst[can_drop]] = True
        start = prob.x0.copy()
        start[pending[can_drop]] = res["x"][can_drop]
        prob = without(prob, drop, start)
        pending = pending[can_drop]

"""Batched Levenberg-Marquardt Gauss-Newton over many TDoA fixes at once.

Every fix takes its own damped step per iteration; the normal equations of all fixes are
built with stacked matrix products and solved in closed form (2 x 2 and 3 x 3 by the
adjugate, about 4x faster than a stacked ``np.linalg.solve`` on these sizes).

Robust losses are handled by reweighting, in two phases per fix. Far from the solution the
normal matrix uses the weights rho'(e^2/c^2) of the gradient (iteratively reweighted least
squares: rho is concave in e^2 for soft_l1 and huber, so the weighted problem majorises the
robust cost and no step runs off to where every residual is capped). Once a step is shorter
than ``_FINE_STEP_M`` the normal matrix takes the curvature weights rho' + 2 rho'' e^2/c^2
(``loss_curvature``, scipy's correction) and steps are capped at that length, so the end
converges like Newton's method even with residuals near Huber's kink. A step is accepted only
when the robust cost does not increase, and the iteration stops at a stationary point of the
same cost scipy's TRF minimises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.solvers.problem import (
    Loss,
    TdoaProblem,
    Whitener,
    loss_curvature,
    loss_weights,
    robust_cost,
    whitened,
)
from workbench.solvers.small import solve_small

#: A fix has converged when its step is shorter than XTOL_M and shorter than CONTRACTION
#: times its last accepted step: near a minimum Gauss-Newton contracts the error by about
#: residual / range (~0.01) per step, so what is left after it is about a micrometre. A fix
#: sliding down a valley with no minimum (a difference longer than its baseline) takes
#: slowly shrinking steps and does not pass the contraction test.
XTOL_M = 1e-4
CONTRACTION = 0.1
#: ... or, whatever the contraction, when its step is shorter than this, metres.
XTOL_FLOOR_M = 1e-7
#: ... or when a step this short fails to lower the cost: the cost is flat to rounding there.
_ROUNDING_STEP_M = 1e-6
#: ... or when an accepted step lowers the cost by less than this fraction.
_FTOL = 1e-14
#: Steps shorter than this switch a robust fix to curvature weights, and cap its steps, metres.
_FINE_STEP_M = 0.01
_LAMBDA0 = 1e-3
_LAMBDA_MAX = 1e12


@dataclass
class _State:
    """The fixes still iterating: their rows in the batch and the working arrays."""

    rows: np.ndarray
    prob: TdoaProblem
    wh: Whitener
    c: np.ndarray
    x: np.ndarray
    e: np.ndarray
    jw: np.ndarray
    cost: np.ndarray
    lam: np.ndarray
    fine: np.ndarray
    last: np.ndarray

    def keep(self, mask: np.ndarray) -> _State:
        idx = np.flatnonzero(mask)
        return _State(
            rows=self.rows[idx],
            prob=self.prob.rows(idx),
            wh=self.wh.rows(idx),
            c=self.c[idx],
            x=self.x[idx],
            e=self.e[idx],
            jw=self.jw[idx],
            cost=self.cost[idx],
            lam=self.lam[idx],
            fine=self.fine[idx],
            last=self.last[idx],
        )


def _row_norms(v: np.ndarray) -> np.ndarray:
    """Return (m,) the Euclidean norm of each row of ``v`` (m, d): ``np.linalg.norm(v,
    axis=1)`` to the bit, without its argument handling (twice per iteration)."""
    return np.sqrt(np.add.reduce(v * v, axis=1))


def _damped_step(st: _State, loss: Loss, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Return the Levenberg-Marquardt steps (m, dims) of every fix in ``st``.

    A coordinate at a bound whose descent direction points out of the box is held fixed (its
    row and column of the normal matrix become the identity), so the others take the step of
    the reduced problem rather than one bent by a coordinate that cannot move.
    """
    jt = st.jw.transpose(0, 2, 1)
    if loss is Loss.LINEAR:
        grad = np.matmul(jt, st.e[:, :, None])[:, :, 0]
        normal = np.matmul(jt, st.jw)
    else:
        wts = loss_weights(st.e, st.c, loss)
        grad = np.matmul(jt, (st.e * wts)[:, :, None])[:, :, 0]
        if np.any(st.fine):
            wts = np.where(st.fine[:, None], loss_curvature(st.e, st.c, loss), wts)
        normal = np.matmul(jt, st.jw * wts[:, :, None])
    diag = np.diagonal(normal, axis1=1, axis2=2)
    floor = 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300
    dims = normal.shape[1]
    damped = normal + np.eye(dims) * (st.lam[:, None] * diag + floor)[:, :, None]
    held = ((st.x <= low) & (grad < 0)) | ((st.x >= high) & (grad > 0))
    if np.any(held):
        free = ~held
        damped = np.where(free[:, :, None] & free[:, None, :], damped, 0.0)
        damped = damped + np.eye(dims) * held[:, :, None]
        grad = np.where(held, 0.0, grad)
    step = solve_small(damped, grad)
    size = _row_norms(step)
    cap = np.where(st.fine & (size > _FINE_STEP_M), _FINE_STEP_M / np.maximum(size, 1e-300), 1.0)
    return step * cap[:, None]


def solve_gn_core(
    prob: TdoaProblem, wh: Whitener, c: np.ndarray, loss: Loss, max_iter: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return (x (n, dims), converged (n,) bool): the batched damped Gauss-Newton solutions."""
    x_out = prob.x0.copy()
    converged = np.zeros(prob.n, dtype=bool)
    frozen = np.zeros(prob.n, dtype=bool)
    _, e, jw = whitened(prob, wh, prob.x0)
    st = _State(
        rows=np.arange(prob.n),
        prob=prob,
        wh=wh,
        c=c,
        x=prob.x0.copy(),
        e=e,
        jw=jw,
        cost=robust_cost(e, c, loss),
        lam=np.full(prob.n, _LAMBDA0),
        fine=np.zeros(prob.n, dtype=bool),
        last=np.full(prob.n, np.inf),
    )
    for _ in range(max_iter):
        if st.rows.size == 0:
            break
        x_try = np.clip(st.x + _damped_step(st, loss, prob.low, prob.high), prob.low, prob.high)
        step = x_try - st.x
        _, e_try, jw_try = whitened(st.prob, st.wh, x_try)
        cost_try = robust_cost(e_try, st.c, loss)
        accept = np.isfinite(cost_try) & (cost_try <= st.cost)
        flat = accept & (st.cost - cost_try <= _FTOL * st.cost)
        if np.all(accept):
            st.x, st.e, st.jw, st.cost = x_try, e_try, jw_try, cost_try
        else:
            st.x[accept], st.e[accept], st.jw[accept] = x_try[accept], e_try[accept], jw_try[accept]
            st.cost[accept] = cost_try[accept]
        st.lam = np.where(accept, np.maximum(st.lam * 0.1, 1e-12), st.lam * 10.0)
        size = _row_norms(step)
        st.fine |= accept & (size < _FINE_STEP_M)
        contracted = (size < XTOL_M) & (size < CONTRACTION * st.last)
        done = contracted | (size < XTOL_FLOOR_M) | (~accept & (size < _ROUNDING_STEP_M)) | flat
        st.last = np.where(accept, size, st.last)
        live = ~frozen[st.rows]
        x_out[st.rows[live]] = st.x[live]
        converged[st.rows[done]] = True
        # Converged fixes may take a few more steps: compacting every working array costs
        # more than iterating them until a quarter of the batch is done. Their solution is
        # the one they converged at (frozen), so a fix does not depend on its batch.
        finished = converged[st.rows] | (st.lam > _LAMBDA_MAX)
        frozen[st.rows[finished]] = True
        if np.count_nonzero(finished) > 0.25 * st.rows.size or np.all(finished):
            st = st.keep(~finished)
    return x_out, converged

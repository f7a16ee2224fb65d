"""What a wrong clock model costs: the actual error of a filter or smoother built on Q-hat.

A Kalman clock whose gains come from an estimated model (h0-hat, h-2-hat, stamp sigma-hat)
while the oscillator follows the true one has an actual error covariance that obeys the
mismatched-filter recursion: the gain from the model's own Riccati recursion, the error
propagated with the true Q and R,

    P_a <- F P_a F' + Q,    P_a <- (I - K H) P_a (I - K H)' + K R K',

and the filter reports its own (claimed) covariance, the model's. Both are taken in steady
state, ``lead_s`` after a SYNC. The two-sided (Rauch-Tung-Striebel) smoother on the model is
the weighted least-squares solution of the chain's process and SYNC equations with the
model's weights; its actual error is that linear estimator's sandwich with the true
covariances (:func:`offline_mismatch_ticks2`). With the model equal to the truth both give
the bounds of :mod:`analyses.table2.bounds`.

A fix weighs each anchor with its clock's claimed variance (plus one RX stamp): its actual
position error is the weighted least-squares sandwich (:func:`fix_rmse_m`), the TDoA
Cramer-Rao bound when the claimed variances are the actual ones. Each anchor's own clock
only; the sync node's part of every offset is taken to cancel in the differences, as in
the bounds.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solveh_banded

from workbench.clocks.base import ClockParams, process_noise_ticks
from workbench.model.constants import TICK_M, TICK_S

#: The steady state is reached when the actual covariance moves less than this (relative).
_RTOL = 1e-12
_MAX_STEPS = 200_000
_BAND = 3


def _transition(dt_ticks: float) -> np.ndarray:
    return np.array([[1.0, dt_ticks], [0.0, 1.0]])


def own_clock(h0: float, hm2: float, sigma_ps: float) -> ClockParams:
    """Return the parameters of one anchor's own clock (factors 1: its oscillator, one stamp)."""
    return ClockParams(
        h0=h0, hm2=hm2, sigma_ts_ps=sigma_ps, clock_pair_factor=1.0, sync_var_factor=1.0
    )


def _lead_var(p: np.ndarray, lead_ticks: float, params: ClockParams) -> float:
    f = _transition(lead_ticks)
    q = process_noise_ticks(np.array(lead_ticks), params)
    return float((f @ p @ f.T + q)[0, 0])


def causal_mismatch_ticks2(
    sync_s: float, leads_s: np.ndarray, true: ClockParams, model: ClockParams
) -> tuple[np.ndarray, np.ndarray]:
    """Return (actual, claimed) (L,) steady-state offset variances, ticks^2, of the causal filter.

    ``leads_s`` (L,): times after a SYNC; ``true``: the oscillator and stamps; ``model``: the
    filter's. Iterated from a SYNC's variance and a wide skew prior to the fixed point.
    """
    dt = sync_s / TICK_S
    f = _transition(dt)
    q_t = process_noise_ticks(np.array(dt), true)
    q_m = process_noise_ticks(np.array(dt), model)
    r_t, r_m = true.sync_var_ticks2, model.sync_var_ticks2
    h = np.array([[1.0, 0.0]])
    p_m = np.diag([r_m, 1e-8])
    p_a = p_m.copy()
    for _ in range(_MAX_STEPS):
        p_m = f @ p_m @ f.T + q_m
        p_a_prior = f @ p_a @ f.T + q_t
        k = p_m[:, :1] / (p_m[0, 0] + r_m)
        a = np.eye(2) - k @ h
        p_m = a @ p_m
        p_m = (p_m + p_m.T) / 2.0
        new = a @ p_a_prior @ a.T + r_t * (k @ k.T)
        done = np.all(np.abs(new - p_a) <= _RTOL * np.abs(new).max())
        p_a = new
        if done:
            break
    leads = np.asarray(leads_s, dtype=float) / TICK_S
    actual = np.array([_lead_var(p_a, lead, true) for lead in leads])
    claimed = np.array([_lead_var(p_m, lead, model) for lead in leads])
    return actual, claimed


def _chain(
    sync_s: float, leads_s: np.ndarray, n_sync: int
) -> tuple[list[float], list[bool], list[int]]:
    """Return (steps ticks, measured per node, query node indices): SYNCs with the queries
    between SYNC ``n_sync // 2`` and the next."""
    dt = sync_s / TICK_S
    mid = n_sync // 2
    leads = sorted(float(x) / TICK_S for x in leads_s)
    steps = [0.0] + [dt] * mid
    measured = [True] * (mid + 1)
    queries, at = [], 0.0
    for lead in leads:
        steps.append(lead - at)
        measured.append(False)
        queries.append(len(steps) - 1)
        at = lead
    steps.append(dt - at)
    measured.append(True)
    steps += [dt] * (n_sync - mid - 2)
    measured += [True] * (n_sync - mid - 2)
    return steps, measured, queries


def offline_mismatch_ticks2(
    sync_s: float,
    leads_s: np.ndarray,
    true: ClockParams,
    model: ClockParams,
    n_sync: int = 400,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (actual, claimed) (L,) offset variances, ticks^2, of the smoother mid-chain.

    Unknowns: the state [offset, skew] at every SYNC and query; equations: a prior on the
    first state, one process step per interval (weight Q-hat^-1, true covariance Q), one
    offset measurement per SYNC (R-hat^-1, R). The estimate is Lambda^-1 A' W b with Lambda =
    A' W A; its error is Lambda^-1 A' W eps, whose covariance is the sandwich with the true
    covariances of eps. Each skew unknown is scaled by one SYNC period so Lambda stays well
    conditioned.
    """
    steps, measured, queries = _chain(sync_s, np.asarray(leads_s), n_sync)
    n = len(steps)
    d = np.diag([1.0, TICK_S / sync_s])  # skew unknown = skew x one period
    dt = np.array(steps[1:])
    f = np.zeros((n - 1, 2, 2))
    f[:, 0, 0] = f[:, 1, 1] = 1.0
    f[:, 0, 1] = dt
    a = np.concatenate([-(f @ d), np.broadcast_to(d, f.shape)], axis=2)  # (n - 1, 2, 4)
    w = np.linalg.inv(process_noise_ticks(dt, model))
    s = process_noise_ticks(dt, true)
    cols = 2 * np.arange(n - 1)[:, None] + np.arange(4)[None, :]  # (n - 1, 4)
    lam = np.zeros((2 * n, 2 * n))
    np.add.at(lam, (cols[:, :, None], cols[:, None, :]), np.einsum("eji,ejk,ekl->eil", a, w, a))
    p0 = np.diag([model.sync_var_ticks2, 1e-8])
    lam[:2, :2] += d @ np.linalg.inv(p0) @ d
    meas = 2 * np.flatnonzero(measured)
    r_m, r_t = model.sync_var_ticks2, true.sync_var_ticks2
    lam[meas, meas] += 1.0 / r_m
    rhs = np.zeros((2 * n, len(queries)))
    rhs[[2 * q for q in queries], np.arange(len(queries))] = 1.0
    band = np.zeros((_BAND + 1, 2 * n))  # Lambda is block tridiagonal: upper band of 3
    for k in range(_BAND + 1):
        band[_BAND - k, k:] = np.diagonal(lam, k)
    z = solveh_banded(band, rhs)  # columns of Lambda^-1 at the queries' offsets
    g = np.einsum("eil,eji,ejk->elk", z[cols], a, w)  # (n - 1, L, 2): gain on each step's noise
    actual = np.einsum("elj,ejk,elk->l", g, s, g)
    g0 = z[:2].T @ d @ np.linalg.inv(p0)  # the prior's residual
    actual += np.einsum("lj,jk,lk->l", g0, p0, g0)
    actual += (r_t / r_m**2) * np.sum(z[meas] ** 2, axis=0)
    claimed = z[[2 * q for q in queries], np.arange(len(queries))]
    order = np.argsort(np.argsort(np.asarray(leads_s, dtype=float)))
    return actual[order], claimed[order]


def fix_rmse_m(
    anchors_m: np.ndarray, points_m: np.ndarray, actual_m2: np.ndarray, claimed_m2: np.ndarray
) -> float:
    """Return the RMSE, m, of weighted TDoA fixes over points and leads, weights from the claims.

    anchors_m : (K, D); points_m : (n, D); actual_m2, claimed_m2 : (L, K) each anchor's arrival
    variance, m^2, per lead: the true one and the one its weight is taken from. TDoA as TOA
    with an unknown emission time, linearised at each point; the position block of the
    weighted least-squares sandwich (A'WA)^-1 A'W S W A (A'WA)^-1, averaged over the points
    and the leads.
    """
    d = points_m[:, None, :] - anchors_m[None, :, :]
    u = d / np.linalg.norm(d, axis=2, keepdims=True)
    a = np.concatenate([u, np.ones(u.shape[:2] + (1,))], axis=2)  # (n, K, D + 1)
    dims = anchors_m.shape[1]
    total = 0.0
    for act, claim in zip(np.atleast_2d(actual_m2), np.atleast_2d(claimed_m2)):
        w = 1.0 / claim
        info = np.einsum("nki,k,nkj->nij", a, w, a)
        meat = np.einsum("nki,k,nkj->nij", a, w * w * act, a)
        inv = np.linalg.inv(info)
        cov = inv @ meat @ inv
        total += float(np.mean(np.trace(cov[:, :dims, :dims], axis1=1, axis2=2)))
    return float(np.sqrt(total / len(np.atleast_2d(actual_m2))))


def arrival_variances_m2(
    sync_s: float,
    leads_s: np.ndarray,
    true: list[ClockParams],
    model: list[ClockParams],
    rx_sigma_ps: float,
    offline: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (actual, claimed) (L, K) arrival variances, m^2: each clock + one RX stamp."""
    rx = (rx_sigma_ps * 1e-12 / TICK_S) ** 2
    fn = offline_mismatch_ticks2 if offline else causal_mismatch_ticks2
    out = np.empty((2, len(leads_s), len(true)))
    for k, (t, m) in enumerate(zip(true, model)):
        out[0, :, k], out[1, :, k] = fn(sync_s, np.asarray(leads_s), t, m)
    return (out[0] + rx) * TICK_M**2, (out[1] + rx) * TICK_M**2

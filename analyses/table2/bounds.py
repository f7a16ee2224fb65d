"""Clock bounds of a TDoA fix: the best causal and the best offline (two-sided) clock estimate.

Per anchor, its own oscillator (white FM h0, random-walk FM h-2; the sync node's wander is
common to all anchors and cancels in every difference) and one RX stamp per SYNC. In steady
state, at ``lead_s`` after a SYNC of period ``sync_s``:

* causal: the Kalman filter's posterior at the SYNC predicted over the lead (the discrete
  Riccati equation's fixed point, reached by running the covariance recursion);
* offline: the Rauch-Tung-Striebel smoother's variance at that instant, every SYNC before
  and after it known (the query is a step without a measurement between two SYNCs).

Both come from one covariance-only pass over a chain of SYNCs long enough that its middle is
in steady state. A fix's bound is then the TDoA Cramer-Rao bound with each anchor's arrival
variance = its clock variance + one RX stamp (:func:`workbench.solvers.crb.crb_tdoa_weighted`).
"""

from __future__ import annotations

import numpy as np

from workbench.clocks.base import ClockParams, process_noise_ticks
from workbench.model.constants import TICK_M, TICK_S


def _transition(dt: float) -> np.ndarray:
    return np.array([[1.0, dt], [0.0, 1.0]])


def clock_variances_ticks2(
    sync_s: float, lead_s: float, h0: float, hm2: float, sigma_ps: float, n_sync: int = 400
) -> tuple[float, float]:
    """Return (causal, offline) steady-state offset variances, ticks^2, ``lead_s`` after a SYNC."""
    one = ClockParams(
        h0=h0, hm2=hm2, sigma_ts_ps=sigma_ps, clock_pair_factor=1.0, sync_var_factor=1.0
    )
    r = one.sync_var_ticks2
    dt, lead = sync_s / TICK_S, lead_s / TICK_S
    mid = n_sync // 2
    # nodes: SYNCs 0..n-1 and the query between SYNC mid and mid + 1
    steps = [dt] * n_sync
    steps[mid + 1] = dt - lead
    steps.insert(mid + 1, lead)
    measured = [True] * (n_sync + 1)
    measured[mid + 1] = False
    p = np.diag([r, 1e-8])
    f_list, prior, post = [], [], []
    for i, (step, meas) in enumerate(zip(steps, measured)):
        f = _transition(step)
        if i:
            p = f @ p @ f.T + process_noise_ticks(np.array(step), one)
        prior.append(p)
        if meas and i:
            k = p[:, 0] / (p[0, 0] + r)
            p = p - np.outer(k, p[0])
        post.append(p)
        f_list.append(f)
    causal = float(prior[mid + 1][0, 0])
    ps = post[-1]
    for i in range(len(steps) - 2, mid, -1):
        gain = post[i] @ f_list[i + 1].T @ np.linalg.inv(prior[i + 1])
        ps = post[i] + gain @ (ps - prior[i + 1]) @ gain.T
    return causal, float(ps[0, 0])


def arrival_sigmas_m(
    sync_s: float,
    leads_s: np.ndarray,
    h0: np.ndarray,
    hm2: np.ndarray,
    sigma_ps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (causal, offline) arrival 1-sigmas (L, K), metres, per lead and anchor.

    ``h0``, ``hm2`` (K,): each anchor's own oscillator; one RANGE RX stamp of ``sigma_ps`` added.
    """
    rx = (sigma_ps * 1e-12 / TICK_S) ** 2
    out = np.empty((2, len(leads_s), len(h0)))
    for i, lead in enumerate(leads_s):
        for k, (a, b) in enumerate(zip(h0, hm2)):
            out[:, i, k] = clock_variances_ticks2(sync_s, float(lead), float(a), float(b), sigma_ps)
    return np.sqrt(out[0] + rx) * TICK_M, np.sqrt(out[1] + rx) * TICK_M

"""Rauch-Tung-Striebel smoothing of a filtered track, batched over tracks, and at any time.

With the filter's posterior (x_i|i, P_i|i) and prediction (x_i+1|i, P_i+1|i) at every step,
backward from the last:

    J_i = P_i|i F_i+1^T P_i+1|i^-1
    x_i|N = x_i|i + J_i (x_i+1|N - x_i+1|i)
    P_i|N = (I - J_i F_i+1) P_i|i (I - J_i F_i+1)^T + J_i (Q_i+1 + P_i+1|N) J_i^T

(the covariance as a sum of PSD terms; equal to P_i|i + J (P_i+1|N - P_i+1|i) J^T, which
cancels badly when the filter has just started). A step that does not follow its
predecessor by the motion model (a track start or reacquisition, a velocity restart, padding)
is a boundary: the smoother does not reach across it.

:func:`smooth_at` gives the smoothed state at any time tau between two steps, as if tau
were a step without a measurement (exact, because F and Q compose over sub-intervals):
x_tau|i = F(tau - t_i) x_i|i, P_tau|i = F P F^T + Q(tau - t_i),
J = P_tau|i F(t_i+1 - tau)^T P_i+1|i^-1, x_tau|N = x_tau|i + J (x_i+1|N - x_i+1|i).
filterpy's ``KalmanFilter.rts_smoother`` is the reference in the tests.
"""

from __future__ import annotations

import numpy as np


def _psd_step(j: np.ndarray, f: np.ndarray, p_f: np.ndarray, q: np.ndarray,
              p_next: np.ndarray) -> np.ndarray:
    """Return (B, nx, nx) (I - J F) P_f (I - J F)^T + J (Q + P_next) J^T."""
    a = np.eye(p_f.shape[-1])[None] - j @ f
    out = a @ p_f @ a.transpose(0, 2, 1) + j @ (q + p_next) @ j.transpose(0, 2, 1)
    return 0.5 * (out + out.transpose(0, 2, 1))


def rts_smooth(x_f: np.ndarray, p_f: np.ndarray, x_p: np.ndarray, p_p: np.ndarray,
               f: np.ndarray, q: np.ndarray, boundary: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Return (x_s (B, n, nx), p_s (B, n, nx, nx)), the smoothed states of B tracks.

    x_f, p_f: the filter's posterior at each of n steps; x_p, p_p: its prediction to each
    step; f, q (B, n, nx, nx): the transition and process noise *into* each step;
    boundary (B, n) True where step i does not follow step i - 1 (also every padded
    step, whose states may be NaN).
    """
    x_s, p_s = x_f.copy(), p_f.copy()
    n = x_f.shape[1]
    for i in range(n - 2, -1, -1):
        go = ~boundary[:, i + 1] & np.isfinite(x_f[:, i, 0]) & np.isfinite(x_s[:, i + 1, 0])
        if not go.any():
            continue
        pf, fn, pp = p_f[go, i], f[go, i + 1], p_p[go, i + 1]
        j = np.linalg.solve(pp, fn @ pf).transpose(0, 2, 1)  # P_f F^T P_p^-1 (P_p symmetric)
        x_s[go, i] = x_f[go, i] + np.einsum("bij,bj->bi", j, x_s[go, i + 1] - x_p[go, i + 1])
        p_s[go, i] = _psd_step(j, fn, pf, q[go, i + 1], p_s[go, i + 1])
    return x_s, p_s


def smooth_at(x_f: np.ndarray, p_f: np.ndarray, x_p_next: np.ndarray, p_p_next: np.ndarray,
              x_s_next: np.ndarray, p_s_next: np.ndarray, f_to: np.ndarray, q_to: np.ndarray,
              f_from: np.ndarray, q_from: np.ndarray, has_next: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Return (x (m, nx), p (m, nx, nx)) smoothed at m times tau between steps i and i + 1.

    x_f, p_f: the posterior of step i; x_p_next, p_p_next: the prediction of step i + 1;
    x_s_next, p_s_next: the smoothed step i + 1; f_to, q_to: transition and noise from
    t_i to tau; f_from, q_from: from tau to t_i+1; has_next (m,) False where there is no
    step i + 1 to smooth with (the result is then the prediction from step i).
    """
    x_tau = np.einsum("mij,mj->mi", f_to, x_f)
    p_tau = f_to @ p_f @ f_to.transpose(0, 2, 1) + q_to
    go = has_next & np.isfinite(x_s_next[:, 0])
    if go.any():
        j = np.linalg.solve(p_p_next[go], f_from[go] @ p_tau[go]).transpose(0, 2, 1)
        x_tau[go] = x_tau[go] + np.einsum("mij,mj->mi", j, x_s_next[go] - x_p_next[go])
        p_tau[go] = _psd_step(j, f_from[go], p_tau[go], q_from[go], p_s_next[go])
    return x_tau, p_tau

"""Interacting multiple models (IMM): the mixing and combination steps, batched over tracks.

Two models (0: quiet, 1: manoeuvring) share one state layout; the track keeps each model's
estimate (x_j, P_j) and its probability mu_j. Per epoch (Blom & Bar-Shalom 1988; Bar-Shalom,
Li, Kirubarajan 11.6.6):

1. Mixing. With the Markov transition matrix Pi (pi_ij = P(model j now | model i before)),
   c_j = sum_i pi_ij mu_i, mu_i|j = pi_ij mu_i / c_j, and each model starts from
   x0_j = sum_i mu_i|j x_i, P0_j = sum_i mu_i|j (P_i + (x_i - x0_j)(x_i - x0_j)^T).
2. Each model predicts and updates from its mixed start (the caller's EKF).
3. Probabilities: mu_j proportional to c_j L_j, L_j the likelihood of the epoch's
   measurements under model j.
4. Output: x = sum_j mu_j x_j, P = sum_j mu_j (P_j + (x_j - x)(x_j - x)^T).

The switching is a continuous-time Markov chain with rates ``to_high_per_s`` (quiet ->
manoeuvring) and ``to_low_per_s``, so Pi depends on the interval and not on the rate the
measurements arrive at: with s = a + b, e = exp(-s dt), pi_01 = a (1 - e) / s and
pi_10 = b (1 - e) / s (exact for two states).
"""

from __future__ import annotations

import numpy as np

#: Floor of a model probability: a model never becomes impossible, so it can take over again.
MU_FLOOR = 1e-9


def transition_matrix(dt_s: np.ndarray, to_high_per_s: float, to_low_per_s: float
                      ) -> np.ndarray:
    """Return Pi (n, 2, 2) over intervals dt_s (n,) of the two-state switching chain."""
    rate = to_high_per_s + to_low_per_s
    moved = -np.expm1(-rate * np.asarray(dt_s, float))  # 1 - e
    out = np.empty(moved.shape + (2, 2))
    out[..., 0, 1] = to_high_per_s / rate * moved
    out[..., 1, 0] = to_low_per_s / rate * moved
    out[..., 0, 0] = 1.0 - out[..., 0, 1]
    out[..., 1, 1] = 1.0 - out[..., 1, 0]
    return out


def mix(mu: np.ndarray, x: np.ndarray, p: np.ndarray, pi: np.ndarray
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (c (T, 2) predicted probabilities, x0 (2, T, nx), p0 (2, T, nx, nx)).

    mu (T, 2); x (2, T, nx), p (2, T, nx, nx) each model's estimate; pi (T, 2, 2).
    """
    c = np.maximum(np.einsum("ti,tij->tj", mu, pi), MU_FLOOR)
    w = pi * mu[:, :, None] / c[:, None, :]  # (T, i, j): mu_i|j
    x0 = np.einsum("tij,itn->jtn", w, x)
    d = x[:, None] - x0[None]  # (i, j, T, nx)
    spread = p[:, None] + d[..., :, None] * d[..., None, :]
    p0 = np.einsum("tij,ijtnm->jtnm", w, spread)
    return c, x0, 0.5 * (p0 + p0.transpose(0, 1, 3, 2))


def probabilities(c: np.ndarray, loglik: np.ndarray) -> np.ndarray:
    """Return mu (T, 2) from predicted c (T, 2) and each model's log-likelihood (2, T)."""
    ll = loglik.T - loglik.max(0)[:, None]
    mu = np.maximum(c * np.exp(ll), MU_FLOOR)
    return mu / mu.sum(1, keepdims=True)


def combine(mu: np.ndarray, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the moment-matched estimate (x (T, nx), p (T, nx, nx)) of the models' mixture."""
    xc = np.einsum("tj,jtn->tn", mu, x)
    d = x - xc[None]
    pc = np.einsum("tj,jtnm->tnm", mu, p + d[..., :, None] * d[..., None, :])
    return xc, 0.5 * (pc + pc.transpose(0, 2, 1))


def log_likelihood(y: np.ndarray, s_var: np.ndarray, valid: np.ndarray, gate_sigma: float
                   ) -> np.ndarray:
    """Return (T,) the Gaussian log-likelihood of scalar innovations y with variances s_var,
    where ``valid``; the squared normalized innovation is capped at gate_sigma^2, so an
    outlier the gate rejects costs every model the same instead of deciding between them."""
    chi2 = np.minimum(y * y / s_var, gate_sigma**2)
    return np.where(valid, -0.5 * (chi2 + np.log(2.0 * np.pi * s_var)), 0.0)

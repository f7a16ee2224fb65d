"""Adaptive process noise: the spectral density scaled by a fading-memory average of the
normalized innovations, batched over tracks.

Each scalar update of the EKF (a whitened pair of a frame, or one logged sample) has an
innovation y with predicted variance S = h P h^T + r. When the motion model and its noise
are right, y^2 / S is chi-square with one degree of freedom, of mean 1; a manoeuvre the
process noise does not cover makes the innovations larger than predicted, a process noise
that is too high makes them smaller. Per track (Bar-Shalom, Li, Kirubarajan 11.2, the
fading-memory normalized innovation squared, here as a continuous level adjustment):

    e_k = alpha e_k-1 + sum_j min(y_j^2 / S_j, g^2)        alpha = exp(-dt / tau)
    n_k = alpha n_k-1 + m_k c(g)                            c(g) = E[min(chi2_1, g^2)]
    lambda_k = clip(e_k / n_k, lambda_min, lambda_max)

over the m_k scalar updates of epoch k (gated ones included: a rejected innovation is
evidence too, capped at the gate g = ``gate_sigma`` so one outlier moves lambda by a bounded
amount), and the next prediction uses the spectral density lambda_k q on every axis. The
memory ``tau`` is in seconds, so the adaptation does not depend on the measurement rate. A
track starts (reacquires, restarts its velocity after a gap) with e = n = n0 c(g), lambda =
1: n0 = 8 scalars, the count at which the ratio's relative standard error sqrt(2 / n) of a
chi-square average is 1/2. docs/methods.md derives the default tau and bounds.

Stability: with S = S0 + lambda G (G >= 0 the process noise's share), the map lambda ->
E[y^2] / S(lambda) is decreasing, with slope of modulus lambda G / (S0 + lambda G) < 1 at
its fixed point, so the level converges and does not oscillate.

The filter records the scale of every prediction (``TrackResult.q_scale``), and the RTS
smoother uses the same process noise sequence. workbench/tracks/kernel.py has the same
formulas per tag.
"""

from __future__ import annotations

import math

import numpy as np

#: The pseudo-count of consistent scalars a track starts with (module docstring).
PRIOR_COUNT = 8.0


def capped_chi2_mean(gate_sigma: float) -> float:
    """Return E[min(chi2_1, g^2)] = (2 Phi(g) - 1) - 2 g phi(g) + 2 g^2 (1 - Phi(g))."""
    g = float(gate_sigma)
    inside = math.erf(g / math.sqrt(2.0))  # 2 Phi(g) - 1
    phi = math.exp(-0.5 * g * g) / math.sqrt(2.0 * math.pi)
    return inside - 2.0 * g * phi + g * g * (1.0 - inside)


def start(gate_sigma: float) -> tuple[float, float]:
    """Return (e, n) of a track that starts: PRIOR_COUNT consistent scalars."""
    c = capped_chi2_mean(gate_sigma)
    return PRIOR_COUNT * c, PRIOR_COUNT * c


def step(e: np.ndarray, n: np.ndarray, nis: np.ndarray, count: np.ndarray, dt_s: np.ndarray,
         tau_s: float, gate_sigma: float, low: float, high: float
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (e, n, lambda) (T,) after an epoch: nis (T,) the sum of its capped normalized
    innovations, count (T,) their number, dt_s (T,) the interval since the last epoch."""
    # math.exp per track, as the compiled loop does: numpy's vectorised exp may differ from
    # libm's in the last bit, which the two loops' agreement (1e-12 m) would see after a restart
    alpha = np.array([math.exp(-d / tau_s) for d in np.asarray(dt_s, float).tolist()])
    e = alpha * e + nis
    n = alpha * n + count * capped_chi2_mean(gate_sigma)
    return e, n, quantize(np.clip(e / n, low, high))


def quantize(scale: np.ndarray) -> np.ndarray:
    """Return the scale on a grid of 2^-20 (exact in binary floating point).

    The numpy and the compiled loops evaluate the innovations in different float orders
    (differences of 1e-16 relative); on a grid, the two give the same process noise unless a
    scale falls within that distance of a grid boundary, so their tracks agree to 1e-12 m
    (the tests) instead of amplifying the difference through Q after a velocity restart. A
    step of 1e-6 in a noise level is far below anything the level is known to.
    """
    return np.floor(scale * GRID + 0.5) / GRID


#: The scale's grid: 2^20 steps per unit.
GRID = float(2**20)

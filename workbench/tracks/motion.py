"""Motion models of the trackers: transition and process noise, batched over tracks.

State per track: position p (d), velocity v (d) and, for the constant-acceleration model,
acceleration a (d), stacked as [p, v] or [p, v, a]. Each axis is an independent
integrator chain driven by white noise of spectral density q on its highest derivative:

    constant velocity (white acceleration, q in m^2/s^3):
        F = [[1, dt], [0, 1]],  Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
    constant acceleration (white jerk, q in m^2/s^5):
        F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],
        Q = q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]

per axis (Bar-Shalom, Li, Kirubarajan, "Estimation with Applications to Tracking and
Navigation", 6.2 and 6.3).

Two refinements, both about what the track does while a direction is not observed:

* ``vertical``: the vertical axis's spectral density as a fraction of the horizontal one
  (ground robots and indoor drones change height far less than they move across the floor).
* ``damping_s`` (CV only, CA ignores it; ``vertical_damping_s`` for z alone): the velocity
  is an Ornstein-Uhlenbeck process with correlation time tau = damping_s,
  dv = -v / tau dt + dw (Singer's model one derivative down, Bar-Shalom 8.2). With
  beta = 1 / tau, e = exp(-beta dt), per axis

      F = [[1, (1 - e) / beta], [0, e]],
      Q = q [[g3 / beta^3, (1 - e)^2 / (2 beta^2)], [., (1 - e^2) / (2 beta)]],
      g3 = x - 2 (1 - e) + (1 - e^2) / 2,  x = beta dt

  so an unobserved velocity decays to zero in a few tau instead of carrying the position
  on; its stationary spread is sqrt(q tau / 2). As tau -> infinity it is the CV model.

The functions take dt as an array, so all tracks of a lockstep step get their matrices in
one call. workbench/tracks/kernel.py has the same formulas per scalar dt.
"""

from __future__ import annotations

import enum
import math

import numpy as np


class MotionModel(enum.StrEnum):
    """The motion model of a track."""

    CV = "cv"  # constant velocity, white acceleration
    CA = "ca"  # constant acceleration, white jerk
    #: Two constant-velocity models, quiet and manoeuvring, mixed by an IMM filter
    #: (workbench/tracks/imm.py); here, the quiet model's formulas.
    IMM = "imm"


def order(model: MotionModel) -> int:
    """Return the number of derivatives per axis the state holds (3 for CA, else 2)."""
    return 3 if model is MotionModel.CA else 2


def axis_psd(dims: int, psd: float, vertical: float = 1.0) -> np.ndarray:
    """Return (dims,) the spectral density per axis: psd across, psd * vertical on z (3-D)."""
    out = np.full(dims, float(psd))
    if dims == 3:
        out[2] = psd * vertical
    return out


def _g3(x: np.ndarray) -> np.ndarray:
    """Return x - 2 (1 - e^-x) + (1 - e^-2x) / 2, by its series where it cancels."""
    direct = x + 2.0 * np.expm1(-x) - 0.5 * np.expm1(-2.0 * x)
    # g3 = sum_{n >= 3} (-1)^(n+1) (2^(n-1) - 2) x^n / n!; to n = 9 it is exact to 1e-13
    series = sum((-1.0) ** (n + 1) * (2.0 ** (n - 1) - 2.0) / math.factorial(n) * x**n
                 for n in range(3, 10))
    return np.where(x < 1e-2, series, direct)


def _axis(dt: np.ndarray, m: int, damping_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Return per-axis (F (n, m, m), Q / q (n, m, m)) for intervals dt (n,)."""
    n = len(dt)
    f = np.zeros((n, m, m))
    qn = np.zeros((n, m, m))
    if damping_s > 0:  # m == 2, Ornstein-Uhlenbeck velocity
        beta = 1.0 / damping_s
        x = beta * dt
        one_e = -np.expm1(-x)  # 1 - e
        one_e2 = -np.expm1(-2.0 * x)  # 1 - e^2
        f[:, 0, 0] = 1.0
        f[:, 0, 1] = one_e / beta
        f[:, 1, 1] = 1.0 - one_e
        qn[:, 0, 0] = _g3(x) / beta**3
        qn[:, 0, 1] = qn[:, 1, 0] = one_e**2 / (2.0 * beta**2)
        qn[:, 1, 1] = one_e2 / (2.0 * beta)
        return f, qn
    for i in range(m):
        for k in range(i, m):
            f[:, i, k] = dt ** (k - i) / math.factorial(k - i)
    for i in range(m):
        for k in range(m):
            # int_0^dt s^(m-1-i) / (m-1-i)! * s^(m-1-k) / (m-1-k)! ds
            power = (m - 1 - i) + (m - 1 - k)
            coef = 1.0 / (math.factorial(m - 1 - i) * math.factorial(m - 1 - k) * (power + 1))
            qn[:, i, k] = coef * dt ** (power + 1)
    return f, qn


def axis_damping(dims: int, damping_s: float, vertical_damping_s: float = 0.0,
                 model: MotionModel = MotionModel.CV) -> np.ndarray:
    """Return (dims,) the velocity correlation time per axis, s (0: undamped):
    ``damping_s`` across, ``vertical_damping_s`` on z (3-D) where set, else ``damping_s``;
    all 0 for the CA model, which has no damped form here."""
    out = np.full(dims, float(damping_s) if model is not MotionModel.CA else 0.0)
    if dims == 3 and vertical_damping_s > 0 and model is not MotionModel.CA:
        out[2] = vertical_damping_s
    return out


def transition(
    dt_s: np.ndarray, dims: int, model: MotionModel, psd: float, vertical: float = 1.0,
    damping_s: float = 0.0, vertical_damping_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (F, Q), each (n, nx, nx) with nx = order * dims, for intervals dt_s (n,) seconds.

    ``psd``: the spectral density of the driving noise (m^2/s^3 for CV, m^2/s^5 for CA)
    across; ``vertical`` its fraction on z; ``damping_s`` > 0: the CV velocity's correlation
    time across, ``vertical_damping_s`` on z (:func:`axis_damping`, module docstring). The
    state is ordered [p (dims), v (dims)(, a (dims))].
    """
    taus = axis_damping(dims, damping_s, vertical_damping_s, model)
    m = order(model)
    dt = np.asarray(dt_s, dtype=np.float64).ravel()
    q_axes = axis_psd(dims, psd, vertical)
    n, nx = len(dt), m * dims
    f, q = np.zeros((n, nx, nx)), np.zeros((n, nx, nx))
    for ax in range(dims):
        f_ax, q_ax = _axis(dt, m, float(taus[ax]))
        idx = np.arange(m) * dims + ax
        f[:, idx[:, None], idx[None, :]] = f_ax
        q[:, idx[:, None], idx[None, :]] = q_ax * q_axes[ax]
    return f, q

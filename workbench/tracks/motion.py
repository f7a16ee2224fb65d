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
Navigation", 6.2 and 6.3). The functions take dt as an array, so all tracks of a lockstep
step get their matrices in one call.
"""

from __future__ import annotations

import enum
import math

import numpy as np


class MotionModel(enum.StrEnum):
    """The motion model of a track."""

    CV = "cv"  # constant velocity, white acceleration
    CA = "ca"  # constant acceleration, white jerk


def order(model: MotionModel) -> int:
    """Return the number of derivatives per axis the state holds (2 for CV, 3 for CA)."""
    return 2 if model is MotionModel.CV else 3


def _bases(dims: int, model: MotionModel) -> tuple[np.ndarray, np.ndarray]:
    """Return the bases (F_j (m, nx, nx), Q_j (2m, nx, nx)) of F = sum_j dt^j F_j and
    Q / q = sum_j dt^j Q_j, m = order(model)."""
    m = order(model)
    eye = np.eye(dims)
    shift = np.eye(m, k=1)
    f_axis = [np.linalg.matrix_power(shift, j) / math.factorial(j) for j in range(m)]
    # Q / q per axis: int_0^dt e^{S s} b b^T e^{S^T s} ds, b = e_m (noise on the last derivative)
    q_axis = np.zeros((2 * m, m, m))
    for i in range(m):
        for k in range(m):
            # entry (i, k): s^(m-1-i) / (m-1-i)! * s^(m-1-k) / (m-1-k)!, integrated over s
            power = (m - 1 - i) + (m - 1 - k)
            coef = 1.0 / (math.factorial(m - 1 - i) * math.factorial(m - 1 - k) * (power + 1))
            q_axis[power + 1, i, k] = coef
    f_b = np.stack([np.kron(fa, eye) for fa in f_axis])
    q_b = np.stack([np.kron(qa, eye) for qa in q_axis])
    return f_b, q_b


_BASES: dict[tuple[int, MotionModel], tuple[np.ndarray, np.ndarray]] = {}


def transition(
    dt_s: np.ndarray, dims: int, model: MotionModel, psd: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return (F, Q), each (n, nx, nx) with nx = order * dims, for intervals dt_s (n,) seconds.

    ``psd``: the spectral density of the driving noise (m^2/s^3 for CV, m^2/s^5 for CA).
    The state is ordered [p (dims), v (dims)(, a (dims))].
    """
    key = (dims, model)
    if key not in _BASES:
        _BASES[key] = _bases(dims, model)
    f_b, q_b = _BASES[key]
    dt = np.asarray(dt_s, dtype=np.float64)
    powers = dt[:, None] ** np.arange(len(q_b))[None, :]
    f = np.tensordot(powers[:, : len(f_b)], f_b, axes=1)
    q = np.tensordot(powers * psd, q_b, axes=1)
    return f, q

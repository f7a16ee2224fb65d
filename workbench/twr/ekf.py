"""twr-ekf: a constant-velocity extended Kalman filter over single ranges.

State [p (d), v (d)] of one tag. Between ranges the tag moves at constant
velocity, disturbed by white acceleration of spectral density q (m^2/s^3):

    F = [[I, dt I], [0, I]],   Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]

Each range r to anchor a updates with h(x) = |p - a| and H = [u^T, 0], u the unit
vector from a to p. A range whose normalized innovation y^2 / S exceeds
``gate_sigma``^2 is rejected; after ``reset_after`` rejections in a row the
position covariance is reopened (the tag was lost) and the next range is taken.
The filter is per event by nature; the matrices are d x 2d, so plain numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus
from workbench.twr.errors import TwrError


@dataclass(frozen=True, slots=True)
class EkfConfig:
    """Tuning of :func:`run_ekf`; every value in SI units as named."""

    accel_psd_m2_s3: float = 0.5
    gate_sigma: float = 4.0
    reset_after: int = 8
    init_pos_sigma_m: float = 0.5
    init_vel_sigma_m_s: float = 0.5
    max_dt_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("accel_psd_m2_s3", "gate_sigma", "init_pos_sigma_m", "init_vel_sigma_m_s",
                     "max_dt_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise TwrError(f"twr-ekf: {name} must be a positive number, got {value!r}")
        if self.reset_after < 1:
            raise TwrError(f"twr-ekf: reset_after must be >= 1, got {self.reset_after!r}")


def _transition(dt_s: float, d: int, q: float) -> tuple[np.ndarray, np.ndarray]:
    eye = np.eye(d)
    f = np.block([[eye, dt_s * eye], [np.zeros((d, d)), eye]])
    qm = q * np.block(
        [[dt_s**3 / 3 * eye, dt_s**2 / 2 * eye], [dt_s**2 / 2 * eye, dt_s * eye]]
    )
    return f, qm


def _initial_cov(d: int, cfg: EkfConfig) -> np.ndarray:
    return np.diag([cfg.init_pos_sigma_m**2] * d + [cfg.init_vel_sigma_m_s**2] * d)


def _predict(x: np.ndarray, p: np.ndarray, dt_s: float, cfg: EkfConfig
             ) -> tuple[np.ndarray, np.ndarray]:
    """Return the state and covariance dt_s later; a gap over max_dt_s restarts the velocity."""
    d = len(x) // 2
    if dt_s > cfg.max_dt_s:
        x, p = x.copy(), p.copy()
        x[d:] = 0.0
        p[d:, d:] = _initial_cov(d, cfg)[d:, d:]
        p[:d, d:] = p[d:, :d] = 0.0
    if dt_s <= 0:
        return x, p
    f, qm = _transition(min(dt_s, cfg.max_dt_s), d, cfg.accel_psd_m2_s3)
    return f @ x, f @ p @ f.T + qm


def _update(x: np.ndarray, p: np.ndarray, h: np.ndarray, y: float, var_m2: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Return the state and covariance after a scalar measurement (Joseph form)."""
    k = (p @ h) / (float(h @ p @ h) + var_m2)
    ikh = np.eye(len(x)) - np.outer(k, h)
    return x + k * y, ikh @ p @ ikh.T + var_m2 * np.outer(k, k)


def run_ekf(
    anchors_m: np.ndarray,
    t_ns: np.ndarray,
    anchor_idx: np.ndarray,
    range_m: np.ndarray,
    var_m2: np.ndarray,
    x0_m: np.ndarray,
    *,
    dims: int = 2,
    cfg: EkfConfig | None = None,
) -> FixBatch:
    """Return one fix per range (n,) of one tag, the filter's state after that range.

    anchors_m (K, 3); t_ns (n,) int64 ascending; anchor_idx (n,) column into anchors_m;
    range_m, var_m2 (n,); x0_m (3,) the starting position (the filter starts at rest
    at t_ns[0]). A rejected range gives status "residual_gate" and no position; after
    a gap over ``max_dt_s`` the velocity is reset to rest with its initial covariance.
    """
    cfg = cfg or EkfConfig()
    a = np.asarray(anchors_m, dtype=np.float64)[:, :dims]
    n = len(t_ns)
    x = np.zeros(2 * dims)
    x[:dims] = np.asarray(x0_m, dtype=np.float64)[:dims]
    if not np.isfinite(x).all():
        raise TwrError(f"twr-ekf: start position {x0_m!r} is not finite")
    p = _initial_cov(dims, cfg)
    xyz, cov = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    innov = np.full(n, np.nan)
    status = np.full(n, FixStatus.OK.value, dtype=STATUS_DTYPE)
    gated_run = 0
    t = np.asarray(t_ns, dtype=np.int64)
    for i in range(n):
        x, p = _predict(x, p, (int(t[i]) - int(t[i - 1])) * 1e-9 if i else 0.0, cfg)
        diff = x[:dims] - a[anchor_idx[i]]
        dist = max(float(np.sqrt(diff @ diff)), 1e-9)
        h = np.concatenate([diff / dist, np.zeros(dims)])
        y = float(range_m[i]) - dist
        innov[i] = abs(y)
        if gated_run >= cfg.reset_after:  # lost: reopen the position, take this range
            p[:dims, :dims] += _initial_cov(dims, cfg)[:dims, :dims]
        elif y * y > cfg.gate_sigma**2 * (float(h @ p @ h) + float(var_m2[i])):
            gated_run += 1
            status[i] = FixStatus.RESIDUAL_GATE.value
            continue
        gated_run = 0
        x, p = _update(x, p, h, y, float(var_m2[i]))
        xyz[i, :dims] = x[:dims]
        cov[i, :dims, :dims] = p[:dims, :dims]
    n_meas = (status == FixStatus.OK.value).astype(np.int64)
    return FixBatch(xyz, cov, np.where(n_meas == 1, innov, np.nan), n_meas, status)

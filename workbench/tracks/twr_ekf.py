"""twr-ekf: a constant-velocity extended Kalman filter over single ranges.

State [p (d), v (d), b] of one tag: position, velocity and the tag's range bias b, the
offset every range of this tag carries whatever the anchor (its antenna delay error, about
+-30 ticks each way per unit: RADIO.md). The anchors' own offsets are per-anchor calibration
(the survey's range_bias_m, from ``uwb-calibrate``); the tag's is estimated online, as a
GNSS receiver estimates its clock bias, and is observable from three or more anchors around
the tag. ``range_bias_sigma_m = 0`` drops b from the state.

Between ranges the tag moves at constant velocity, disturbed by white acceleration of
spectral density q (m^2/s^3), and b walks slowly (temperature: 2.15 mm/degC):

    F = [[I, dt I, 0], [0, I, 0], [0, 0, 1]],
    Q = [[q dt^3/3 I, q dt^2/2 I, 0], [q dt^2/2 I, q dt I, 0], [0, 0, w^2 dt]]

Each range r to anchor a updates with h(x) = |p - a| + b and H = [u^T, 0, 1], u the unit
vector from a to p. A range whose normalized innovation z = |y| / sqrt(S) exceeds
``gate_sigma`` is rejected; one past ``huber_k`` is taken with Huber's weight k / z (its
variance inflated so the gain shrinks by that factor), so an NLOS range that passes the
gate pulls the track by a bounded amount. After ``reset_after`` rejections in a row the
position covariance is reopened (the tag was lost) and the next ``reset_after`` ranges are
taken ungated at full weight while the track reacquires.
The filter is per event by nature; the matrices are at most 7 x 7, so plain numpy.
``smooth=True`` runs the RTS smoother (workbench/tracks/rts.py) over the whole track
afterwards; a reacquisition or a velocity restart is a boundary it does not cross.
:class:`TwrEkf` is the filter carried from one piece of ranges to the next (a streamed
replay's windows), with the steps the smoother needs (:class:`EkfSteps`, :func:`smoothed`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from workbench.model.errors import TwrError
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus
from workbench.tracks.rts import rts_smooth


@dataclass(frozen=True, slots=True)
class EkfConfig:
    """Tuning of :func:`run_ekf`; every value in SI units as named (0 turns an option off)."""

    accel_psd_m2_s3: float = 0.5
    gate_sigma: float = 4.0
    reset_after: int = 8
    init_pos_sigma_m: float = 0.5
    init_vel_sigma_m_s: float = 0.5
    max_dt_s: float = 2.0
    #: When the track is lost, the position's 1-sigma is reopened to this.
    reopen_pos_sigma_m: float = 2.0
    #: Prior 1-sigma of the tag's range bias; 0 leaves the bias out of the state.
    range_bias_sigma_m: float = 0.2
    #: Random walk of the range bias, m per root second.
    range_bias_walk_m_sqrt_s: float = 0.001
    #: Huber's constant on the normalized innovation (1.345: 95 % efficiency on Gaussian
    #: noise); 0 takes every ungated range at full weight.
    huber_k: float = 1.345

    def __post_init__(self) -> None:
        for name in ("accel_psd_m2_s3", "gate_sigma", "init_pos_sigma_m", "init_vel_sigma_m_s",
                     "max_dt_s", "reopen_pos_sigma_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise TwrError(f"twr-ekf: {name} must be a positive number, got {value!r}")
        for name in ("range_bias_sigma_m", "range_bias_walk_m_sqrt_s", "huber_k"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise TwrError(f"twr-ekf: {name} must be a number >= 0, got {value!r}")
        if self.reset_after < 1:
            raise TwrError(f"twr-ekf: reset_after must be >= 1, got {self.reset_after!r}")

    @property
    def has_bias(self) -> bool:
        """Return whether the state carries the tag's range bias."""
        return self.range_bias_sigma_m > 0


@dataclass(frozen=True, slots=True)
class EkfTrack:
    """The filter's output: one fix per range, and the range-bias estimate after each."""

    fixes: FixBatch
    #: (n,) the tag's range bias after each range, metres (0 without the bias state).
    range_bias_m: np.ndarray
    #: (n,) its 1-sigma, metres (0 without the bias state).
    range_bias_sigma_m: np.ndarray


def _transition(dt_s: float, d: int, cfg: EkfConfig) -> tuple[np.ndarray, np.ndarray]:
    n = 2 * d + cfg.has_bias
    f, qm = np.eye(n), np.zeros((n, n))
    q = cfg.accel_psd_m2_s3
    for i in range(d):
        f[i, d + i] = dt_s
        qm[i, i], qm[d + i, d + i] = q * dt_s**3 / 3, q * dt_s
        qm[i, d + i] = qm[d + i, i] = q * dt_s**2 / 2
    if cfg.has_bias:
        qm[-1, -1] = cfg.range_bias_walk_m_sqrt_s**2 * dt_s
    return f, qm


def _initial_cov(d: int, cfg: EkfConfig) -> np.ndarray:
    bias = [cfg.range_bias_sigma_m**2] if cfg.has_bias else []
    return np.diag([cfg.init_pos_sigma_m**2] * d + [cfg.init_vel_sigma_m_s**2] * d + bias)


def _reopened(p: np.ndarray, d: int, cfg: EkfConfig) -> np.ndarray:
    """Return the covariance of a lost track: the position reopened to ``reopen_pos_sigma_m``
    and decorrelated; velocity and bias keep theirs (the tag's bias did not change)."""
    p = p.copy()
    pos = slice(0, d)
    p[pos, :] = p[:, pos] = 0.0
    p[pos, pos] = np.eye(d) * max(cfg.reopen_pos_sigma_m, cfg.init_pos_sigma_m) ** 2
    return p


def _predict(x: np.ndarray, p: np.ndarray, dt_s: float, d: int, cfg: EkfConfig
             ) -> tuple[np.ndarray, np.ndarray]:
    """Return the state and covariance dt_s later; a gap over max_dt_s restarts the velocity."""
    if dt_s > cfg.max_dt_s:
        x, p = x.copy(), p.copy()
        v = slice(d, 2 * d)
        x[v] = 0.0
        p[v, :] = p[:, v] = 0.0
        p[v, v] = np.eye(d) * cfg.init_vel_sigma_m_s**2
    if dt_s <= 0:
        return x, p
    f, qm = _transition(min(dt_s, cfg.max_dt_s), d, cfg)
    return f @ x, f @ p @ f.T + qm


def _update(x: np.ndarray, p: np.ndarray, h: np.ndarray, y: float, var_m2: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Return the state and covariance after a scalar measurement (Joseph form)."""
    k = (p @ h) / (float(h @ p @ h) + var_m2)
    ikh = np.eye(len(x)) - np.outer(k, h)
    return x + k * y, ikh @ p @ ikh.T + var_m2 * np.outer(k, k)


def _huber_var(var_m2: float, s_m2: float, z: float, k: float) -> float:
    """Return the measurement variance that gives a range of normalized innovation z the
    Huber weight k / z: the innovation variance grows from S to S z / k."""
    if k <= 0 or z <= k:
        return var_m2
    return var_m2 + s_m2 * (z / k - 1.0)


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
    smooth: bool = False,
) -> EkfTrack:
    """Return the track of one tag: a fix per range, the filter's state after that range.

    anchors_m (K, 3); t_ns (n,) int64 ascending; anchor_idx (n,) column into anchors_m;
    range_m, var_m2 (n,); x0_m (3,) the starting position (the filter starts at rest, with
    zero range bias, at t_ns[0]). A rejected range gives status "residual_gate" and no
    position; after a gap over ``max_dt_s`` the velocity is reset to rest. ``smooth``: the
    fixes are the RTS-smoothed states. The whole track is :class:`TwrEkf` fed once.
    """
    ekf = TwrEkf(anchors_m, x0_m, dims=dims, cfg=cfg, history=smooth)
    track, steps = ekf.run(t_ns, anchor_idx, range_m, var_m2)
    return track if steps is None else smoothed(track, steps, ekf.cfg, dims)


class EkfSteps(NamedTuple):
    """The filter's predictions and posteriors per range, for the RTS smoother: x_p, x_f
    (n, nx), p_p, p_f (n, nx, nx), the transition and noise into each range f, q
    (n, nx, nx), and boundary (n,) where a range does not follow the one before it (the
    track's first, a velocity restart, a reacquisition)."""

    x_p: np.ndarray
    x_f: np.ndarray
    p_p: np.ndarray
    p_f: np.ndarray
    f: np.ndarray
    q: np.ndarray
    boundary: np.ndarray

    @staticmethod
    def concat(parts: list[EkfSteps]) -> EkfSteps:
        """Return consecutive pieces as one."""
        return EkfSteps(*(np.concatenate(cols) for cols in zip(*parts)))

    def rows(self, sel: slice) -> EkfSteps:
        """Return the steps at ``sel``."""
        return EkfSteps(*(a[sel] for a in self))


class TwrEkf:
    """The twr-ekf filter of one tag, carried from one call of :meth:`run` to the next: the
    state and covariance, the time of the last range, the runs of gated and reacquiring
    ranges. Ranges fed in pieces give the track of one :func:`run_ekf` call, bit for bit."""

    def __init__(self, anchors_m: np.ndarray, x0_m: np.ndarray, *, dims: int = 2,
                 cfg: EkfConfig | None = None, history: bool = False) -> None:
        self.cfg = cfg or EkfConfig()
        self.dims, self.history = dims, history
        self.anchors_m = np.asarray(anchors_m, dtype=np.float64)[:, :dims]
        self.x = np.zeros(2 * dims + self.cfg.has_bias)
        self.x[:dims] = np.asarray(x0_m, dtype=np.float64)[:dims]
        if not np.isfinite(self.x).all():
            raise TwrError(f"twr-ekf: start position {x0_m!r} is not finite")
        self.p = _initial_cov(dims, self.cfg)
        self.gated_run = self.reacquire = 0
        self.t_ns: int | None = None

    def run(self, t_ns: np.ndarray, anchor_idx: np.ndarray, range_m: np.ndarray,
            var_m2: np.ndarray) -> tuple[EkfTrack, EkfSteps | None]:
        """Return the track of these ranges (after the ones fed before; :func:`run_ekf`'s
        arguments), and with ``history`` the steps the smoother needs."""
        cfg, dims, a = self.cfg, self.dims, self.anchors_m
        n, nx = len(t_ns), len(self.x)
        x, p = self.x, self.p
        xyz, cov = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
        innov, bias, bias_sd = np.full(n, np.nan), np.zeros(n), np.zeros(n)
        status = np.full(n, FixStatus.OK.value, dtype=STATUS_DTYPE)
        gated_run, reacquire = self.gated_run, self.reacquire
        t = np.asarray(t_ns, dtype=np.int64)
        h = np.zeros(nx)
        if cfg.has_bias:
            h[-1] = 1.0
        hist = _History(n, nx, first=self.t_ns is None) if self.history else None
        for i in range(n):
            before = int(t[i - 1]) if i else self.t_ns
            dt_s = (int(t[i]) - before) * 1e-9 if before is not None else 0.0
            if hist is not None:
                hist.before(i, dt_s, dims, cfg)
            x, p = _predict(x, p, dt_s, dims, cfg)
            if hist is not None:
                hist.predicted(i, x, p)
            diff = x[:dims] - a[anchor_idx[i]]
            dist = max(float(np.sqrt(diff @ diff)), 1e-9)
            h[:dims] = diff / dist
            y = float(range_m[i]) - dist - (x[-1] if cfg.has_bias else 0.0)
            s = float(h @ p @ h) + float(var_m2[i])
            innov[i] = abs(y)
            if gated_run >= cfg.reset_after:  # lost: reopen the position, reacquire
                p = _reopened(p, dims, cfg)
                if hist is not None:
                    hist.boundary[i] = True
                s = float(h @ p @ h) + float(var_m2[i])
                reacquire = cfg.reset_after
            if reacquire:  # the next reset_after ranges are taken ungated, at full weight
                reacquire -= 1
                z = 0.0
            elif y * y > cfg.gate_sigma**2 * s:
                gated_run += 1
                status[i] = FixStatus.RESIDUAL_GATE.value
                bias[i], bias_sd[i] = _bias_of(x, p, cfg)
                if hist is not None:
                    hist.filtered(i, x, p)
                continue
            else:
                z = abs(y) / np.sqrt(s)
            gated_run = 0
            var = _huber_var(float(var_m2[i]), s, z, cfg.huber_k)
            x, p = _update(x, p, h, y, var)
            if hist is not None:
                hist.filtered(i, x, p)
            xyz[i, :dims] = x[:dims]
            cov[i, :dims, :dims] = p[:dims, :dims]
            bias[i], bias_sd[i] = _bias_of(x, p, cfg)
        self.x, self.p, self.gated_run, self.reacquire = x, p, gated_run, reacquire
        if n:
            self.t_ns = int(t[-1])
        n_meas = (status == FixStatus.OK.value).astype(np.int64)
        fixes = FixBatch(xyz, cov, np.where(n_meas == 1, innov, np.nan), n_meas, status)
        return EkfTrack(fixes, bias, bias_sd), None if hist is None else hist.steps()


def smoothed(track: EkfTrack, steps: EkfSteps, cfg: EkfConfig, dims: int) -> EkfTrack:
    """Return the track with the RTS-smoothed states of its ok fixes (``steps`` its
    filter's, the same rows)."""
    return smoothed_many([track], [steps], cfg, dims)[0]


def smoothed_many(tracks: list[EkfTrack], steps: list[EkfSteps], cfg: EkfConfig,
                  dims: int) -> list[EkfTrack]:
    """Return :func:`smoothed` of several tracks, in one RTS pass batched over them (the
    shorter ones padded at the end with boundary steps, which the smoother does not use)."""
    n = max(len(s.boundary) for s in steps)
    nx = steps[0].x_f.shape[1]

    def pad(name: str) -> np.ndarray:
        first = getattr(steps[0], name)
        out = np.full((len(steps), n, *first.shape[1:]), np.nan)
        for b, s in enumerate(steps):
            out[b, :len(s.boundary)] = getattr(s, name)
        return out

    boundary = np.ones((len(steps), n), dtype=bool)
    for b, s in enumerate(steps):
        boundary[b, :len(s.boundary)] = s.boundary
    f = pad("f")
    f[np.isnan(f)] = np.broadcast_to(np.eye(nx), f.shape)[np.isnan(f)]
    xs, ps = rts_smooth(pad("x_f"), pad("p_f"), pad("x_p"), pad("p_p"), f,
                        np.nan_to_num(pad("q")), boundary)
    return [_with_states(t, xs[b, :len(s.boundary)], ps[b, :len(s.boundary)], cfg, dims)
            for b, (t, s) in enumerate(zip(tracks, steps))]


def _with_states(track: EkfTrack, xs: np.ndarray, ps: np.ndarray, cfg: EkfConfig,
                 dims: int) -> EkfTrack:
    """Return the track with the states ``xs``, ``ps`` (n, nx[, nx]) at its ok fixes."""
    f = track.fixes
    ok = f.status == FixStatus.OK.value
    xyz, cov = f.xyz_m.copy(), f.cov_m2.copy()
    xyz[ok, :dims], cov[ok, :dims, :dims] = xs[ok, :dims], ps[ok, :dims, :dims]
    bias = np.where(ok, xs[:, -1], track.range_bias_m) if cfg.has_bias else track.range_bias_m
    fixes = FixBatch(xyz, cov, f.residual_rms_m, f.n_meas, f.status)
    return EkfTrack(fixes, bias, track.range_bias_sigma_m)


class _History:
    """The filter's predictions and posteriors per range, for the RTS smoother."""

    def __init__(self, n: int, nx: int, first: bool) -> None:
        self.x_p, self.x_f = np.zeros((n, nx)), np.zeros((n, nx))
        self.p_p, self.p_f = np.zeros((n, nx, nx)), np.zeros((n, nx, nx))
        self.f, self.q = np.tile(np.eye(nx), (n, 1, 1)), np.zeros((n, nx, nx))
        self.boundary = np.zeros(n, dtype=bool)
        if first and n:
            self.boundary[0] = True

    def before(self, i: int, dt_s: float, d: int, cfg: EkfConfig) -> None:
        """Record the transition into range i (a velocity restart is a boundary)."""
        if dt_s > cfg.max_dt_s:
            self.boundary[i] = True
        elif dt_s > 0:
            self.f[i], self.q[i] = _transition(dt_s, d, cfg)

    def predicted(self, i: int, x: np.ndarray, p: np.ndarray) -> None:
        self.x_p[i], self.p_p[i] = x, p

    def filtered(self, i: int, x: np.ndarray, p: np.ndarray) -> None:
        self.x_f[i], self.p_f[i] = x, p

    def steps(self) -> EkfSteps:
        return EkfSteps(self.x_p, self.x_f, self.p_p, self.p_f, self.f, self.q, self.boundary)


def _bias_of(x: np.ndarray, p: np.ndarray, cfg: EkfConfig) -> tuple[float, float]:
    """Return (range bias, its 1-sigma) of a state, metres; zeros without the bias state."""
    if not cfg.has_bias:
        return 0.0, 0.0
    return float(x[-1]), float(np.sqrt(p[-1, -1]))

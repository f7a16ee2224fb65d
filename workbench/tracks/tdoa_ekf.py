"""tdoa-track: an extended Kalman filter over single TDoA measurements, many tags in lockstep.

State per tag [p, v] (constant velocity) or [p, v, a] (constant acceleration),
workbench/tracks/motion.py; or two constant-velocity models, quiet and manoeuvring, mixed
by an IMM (workbench/tracks/imm.py; compiled for frames, not for logged samples). A
measurement is a weighted sum of distances to the anchors, z = sum_k c_k |p - A_k|, with
H = [sum_k c_k u_k^T, 0] (u_k the unit vector from anchor k to p). A logged sample of
anchors (a, b) is c = e_b - e_a (ddiff = |p - b| - |p - a|).

Epochs are the times at which measurements arrive: one logged sample (:class:`PairEpochs`),
or one RANGE frame after clock mapping (:class:`FrameEpochs`). At each epoch the state is
predicted once and then updated by the epoch's measurements one scalar at a time. A frame's
pairs share their reference anchor, R = diag(v_b) + v_ref 1 1^T; the frame's pair vector
is whitened with the Cholesky factor L of R (z' = L^-1 z, c' = L^-1 c), which makes the
components independent with unit variance, so sequential scalar updates are exact.

Robustness, per scalar update:

* Mahalanobis gate: a measurement with y^2 > gate_sigma^2 S is rejected.
* Huber weighting, iterated within the update: the measurement variance becomes r / w with
  w = min(1, k sqrt(r) / |e|), e the residual of the updated state (for the linearized
  model e = y r_w / S_w); the weight is iterated ``huber_iters`` times, the fixed point of
  the M-estimate that weighs the prior as Gaussian and the measurement by Huber's loss.
* NLOS gate of a frame, one-sided per anchor: NLOS only lengthens a path, so anchor k's
  arrival, against the prediction, e_k = c tau_k - |p - A_k|, exceeds the frame's common
  offset (the tag's transmit time; estimated by the median over the anchors) only when
  late. An anchor whose excess is above ``nlos_sigma`` times its predicted sigma is left
  out of the frame before the pairs are formed, and the reference is the first anchor
  left (a late reference would bias every pair of the frame).

The track starts from a snapshot fix (the caller's per-epoch least-squares fixes), is lost
after ``reset_after`` rejected measurements in a row, when it disagrees with ``reset_after``
snapshot fixes in a row (by ``snapshot_gate_sigma``), when it leaves the bounds, or when its
position sigma exceeds ``lost_sigma_m``, and then reacquires from the newest snapshot fix no
older than ``reacquire_age_s`` (else it reopens its position covariance). A gap over ``max_dt_s``
restarts the velocity. Each reacquisition starts a new segment, over which the smoother
(workbench/tracks/rts.py) does not reach.

Lockstep: the k-th epoch of every tag is processed together, so one Python step costs the
same for one tag or a hundred; the filter is per epoch by nature.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from workbench.model.errors import TrackError
from workbench.tracks import adaptive, imm
from workbench.tracks.motion import MotionModel, axis_damping, axis_psd, order, transition


@dataclass(frozen=True, slots=True)
class TrackConfig:
    """Tuning of :func:`run_track`; SI units as named; 0 turns an option off where noted."""

    model: MotionModel = MotionModel.CV
    #: Spectral density of the driving noise: m^2/s^3 (white acceleration, CV) or m^2/s^5
    #: (white jerk, CA); with adaptive noise the nominal level the scale multiplies
    #: (docs/methods.md, "Adaptive process noise").
    psd: float = 10.0
    #: The vertical axis's spectral density as a fraction of ``psd`` (3-D; 1: the same as across).
    vertical_psd_ratio: float = 1.0
    #: The velocity's correlation time, s (Ornstein-Uhlenbeck); 0: undamped. CV only: the
    #: CA model ignores both damping times.
    damping_s: float = 0.0
    #: The vertical velocity's correlation time, s (3-D, CV); 0: as ``damping_s``.
    vertical_damping_s: float = 0.0
    gate_sigma: float = 4.0
    #: Huber's constant on the normalized residual; 0: every ungated measurement at full weight.
    huber_k: float = 1.345
    huber_iters: int = 3
    #: One-sided per-anchor NLOS gate of a frame, in predicted sigmas; 0: off.
    nlos_sigma: float = 5.0
    reset_after: int = 10
    #: A track farther from the snapshot fixes than this many sigmas (their covariance and
    #: its own), at reset_after snapshot fixes in a row, is lost; 0: off.
    snapshot_gate_sigma: float = 5.0
    lost_sigma_m: float = 3.0
    reacquire_age_s: float = 1.0
    init_vel_sigma_m_s: float = 1.0
    init_acc_sigma_m_s2: float = 2.0
    reopen_pos_sigma_m: float = 1.0
    max_dt_s: float = 2.0
    #: IMM (model "imm"): the quiet CV model's spectral density, m^2/s^3 (``psd`` is the
    #: single models' level).
    imm_psd_low: float = 5.0
    #: IMM (model "imm"): the manoeuvring CV model's spectral density, m^2/s^3 (``psd`` is
    #: the quiet model's).
    imm_psd_high: float = 100.0
    #: IMM: the switching rates, quiet -> manoeuvring and back, 1/s (workbench/tracks/imm.py).
    imm_to_high_per_s: float = 0.2
    imm_to_low_per_s: float = 2.0
    #: IMM: the manoeuvring model's probability when a track starts or reacquires.
    imm_init_high: float = 0.2
    #: Adaptive process noise (workbench/tracks/adaptive.py): the memory of the innovation
    #: average, s; 0: off (the spectral density stays ``psd``). CV and CA; the IMM ignores it.
    adapt_tau_s: float = 0.5
    #: The bounds of the adaptive scale of ``psd`` (docs/methods.md derives all three).
    adapt_min: float = 0.2
    adapt_max: float = 5.0

    def __post_init__(self) -> None:
        positive = ("psd", "imm_psd_low", "gate_sigma", "lost_sigma_m", "reacquire_age_s",
                    "init_vel_sigma_m_s", "init_acc_sigma_m_s2", "reopen_pos_sigma_m",
                    "max_dt_s", "imm_psd_high", "imm_to_high_per_s", "imm_to_low_per_s")
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise TrackError(f"track: {name} must be a positive number, got {value!r}")
        for name in ("huber_k", "nlos_sigma", "snapshot_gate_sigma", "vertical_psd_ratio",
                     "damping_s", "vertical_damping_s", "adapt_tau_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise TrackError(f"track: {name} must be a number >= 0, got {value!r}")
        if self.reset_after < 1 or self.huber_iters < 1:
            raise TrackError("track: reset_after and huber_iters must be >= 1")
        if not (np.isfinite(self.adapt_min) and np.isfinite(self.adapt_max)
                and 0.0 < self.adapt_min <= 1.0 <= self.adapt_max):
            raise TrackError("track: adapt_min and adapt_max must satisfy 0 < adapt_min <= 1 <= "
                             f"adapt_max, got {self.adapt_min!r}, {self.adapt_max!r}")
        if not 0.0 < self.imm_init_high < 1.0:
            raise TrackError(f"track: imm_init_high must be in (0, 1), got {self.imm_init_high!r}")

    @property
    def level(self) -> float:
        """Return the spectral density of the motion model: ``psd``, the IMM's quiet model's
        ``imm_psd_low``."""
        return self.imm_psd_low if self.model is MotionModel.IMM else self.psd

    @property
    def adaptive(self) -> bool:
        """Return True where the process noise adapts (not the IMM, not with adapt_tau_s 0)."""
        return self.adapt_tau_s > 0 and self.model is not MotionModel.IMM

    def transition(self, dt_s: np.ndarray, dims: int, scale: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Return (F, Q) (n, nx, nx) of this configuration's motion model over dt_s (n,);
        ``scale`` (n,) multiplies each Q (the adaptive level, :mod:`workbench.tracks.adaptive`)."""
        if scale is None:
            return transition(dt_s, dims, self.model, self.level, self.vertical_psd_ratio,
                              self.damping_s, self.vertical_damping_s)
        f, q = transition(dt_s, dims, self.model, 1.0, 1.0, self.damping_s,
                          self.vertical_damping_s)
        # Q's blocks are per axis: row r is axis r % dims; (psd_axis x scale) as the kernel does
        per_axis = axis_psd(dims, self.level, self.vertical_psd_ratio)
        fac = per_axis[np.arange(q.shape[-1]) % dims][None, :] * np.asarray(scale, float)[:, None]
        return f, q * fac[:, :, None]


@dataclass(frozen=True)
class PairEpochs:
    """One logged TDoA sample per epoch, T tags in lockstep (E epochs, NaN time: padding).

    t_s (T, E) seconds; a, b (T, E) anchor indices; z_m (T, E) = |p - b| - |p - a|;
    var_m2 (T, E).
    """

    t_s: np.ndarray
    a: np.ndarray
    b: np.ndarray
    z_m: np.ndarray
    var_m2: np.ndarray


@dataclass(frozen=True)
class FrameEpochs:
    """One RANGE frame per epoch: arrival times x c and their variances, T tags in lockstep.

    t_s (T, E) seconds (NaN: padding); toa_m (T, E, K) arrival time x c in the sync node's
    time base, metres from any per-frame origin (NaN: not heard or not mapped);
    var_m2 (T, E, K) each arrival's variance (clock model + timestamp noise).
    """

    t_s: np.ndarray
    toa_m: np.ndarray
    var_m2: np.ndarray


@dataclass(frozen=True)
class Snapshots:
    """Snapshot fixes a track starts and reacquires from, per tag, time-ordered.

    t_s (T, F) seconds, NaN padding; xyz_m (T, F, dims); var_m2 (T, F) the position
    variance per axis to start with.
    """

    t_s: np.ndarray
    xyz_m: np.ndarray
    var_m2: np.ndarray


@dataclass(frozen=True)
class TrackResult:
    """The filter's states and what each measurement did, (T, E, ...) as the epochs.

    x, p: filtered state (nx,) and covariance (nx, nx) after each epoch (NaN before the
    track starts); x_pred, p_pred: the prediction to each epoch; dt_s (T, E) the interval
    predicted over; segment (T, E) True where a track starts or reacquires; live (T, E)
    True where the track has a state. Per measurement slot (T, E, M): pair_a, pair_b
    (-1: none), innovation_m (prediction residual of the pair), sigma_m (its predicted
    sigma), rejected (gated: Mahalanobis or NLOS). lost (T,) times each track was lost.
    model_prob (T, E, 2): the IMM's model probabilities (quiet, manoeuvring) after each
    epoch (NaN where no state); (T, E, 0) for a single model. q_scale (T, E): the factor
    on the process noise of the prediction into each epoch (1 where it does not adapt; NaN
    where no state), which the smoother uses too.
    """

    x: np.ndarray
    p: np.ndarray
    x_pred: np.ndarray
    p_pred: np.ndarray
    dt_s: np.ndarray
    segment: np.ndarray
    live: np.ndarray
    pair_a: np.ndarray
    pair_b: np.ndarray
    innovation_m: np.ndarray
    sigma_m: np.ndarray
    rejected: np.ndarray
    lost: np.ndarray
    model_prob: np.ndarray
    q_scale: np.ndarray


@dataclass
class TrackCarry:
    """What the compiled loops carry per tag from one call of :func:`run_track` to the next
    (the T rows match the epochs' tags): state x (T, nx) and p (T, nx, nx); floats (T, 4):
    time of the last epoch, the adaptive level's two sums and its scale; integers (T, 3):
    live, rejected and disagreeing runs (kernel.py's ``C_*`` layout); the IMM's per-model
    x (T, 2, nx), p (T, 2, nx, nx) and probabilities (T, 2). Updated in place."""

    x: np.ndarray
    p: np.ndarray
    flt: np.ndarray
    ints: np.ndarray
    model_x: np.ndarray
    model_p: np.ndarray
    mu: np.ndarray

    @classmethod
    def start(cls, t_count: int, nx: int, cfg: TrackConfig) -> TrackCarry:
        """Return the carry of T tags without a track yet."""
        eye = np.tile(np.eye(nx), (t_count, 1, 1))
        flt = np.zeros((t_count, 4))
        flt[:, 0], flt[:, 3] = np.nan, 1.0
        return cls(np.zeros((t_count, nx)), eye, flt, np.zeros((t_count, 3), np.int64),
                   np.zeros((t_count, 2, nx)), np.tile(np.eye(nx), (t_count, 2, 1, 1)),
                   np.tile([1.0 - cfg.imm_init_high, cfg.imm_init_high], (t_count, 1)))

    def rows(self, idx: np.ndarray) -> TrackCarry:
        """Return the carry of the tags ``idx`` (a copy; :meth:`put` stores it back)."""
        return TrackCarry(*(np.ascontiguousarray(getattr(self, f)[idx]) for f in _CARRY))

    def put(self, idx: np.ndarray, other: TrackCarry) -> None:
        """Store ``other`` (the tags ``idx``) into this carry."""
        for f in _CARRY:
            getattr(self, f)[idx] = getattr(other, f)

    def grow(self, t_count: int, cfg: TrackConfig) -> TrackCarry:
        """Return this carry with fresh rows appended up to T tags."""
        more = TrackCarry.start(t_count - len(self.x), self.x.shape[1], cfg)
        return TrackCarry(*(np.concatenate([getattr(self, f), getattr(more, f)])
                            for f in _CARRY))


_CARRY = ("x", "p", "flt", "ints", "model_x", "model_p", "mu")


@dataclass
class _State:
    """The mutable lockstep state of T tracks."""

    x: np.ndarray  # (T, nx)
    p: np.ndarray  # (T, nx, nx)
    live: np.ndarray  # (T,) bool
    t_last: np.ndarray  # (T,)
    gated_run: np.ndarray  # (T,) int
    lost: np.ndarray  # (T,) int
    apart_run: np.ndarray  # (T,) int: snapshot fixes in a row the track disagreed with
    nis_e: np.ndarray  # (T,) the adaptive level's fading sums (adaptive.py)
    nis_n: np.ndarray
    scale: np.ndarray  # (T,) the factor on the process noise of the next prediction


def _initial_cov(var_pos: float, dims: int, cfg: TrackConfig) -> np.ndarray:
    sig = [var_pos] * dims + [cfg.init_vel_sigma_m_s**2] * dims
    if cfg.model is MotionModel.CA:
        sig += [cfg.init_acc_sigma_m_s2**2] * dims
    return np.diag(sig)


def _acquire(st: _State, need: np.ndarray, t: np.ndarray, snaps: Snapshots, dims: int,
             cfg: TrackConfig) -> np.ndarray:
    """Start or reacquire the tracks ``need`` at times t; return (T,) True where a segment
    starts. A lost track without a fresh snapshot fix reopens its position covariance."""
    started = np.zeros(len(t), dtype=bool)
    for i in np.flatnonzero(need):
        ts = snaps.t_s[i]
        j = int(np.searchsorted(ts[np.isfinite(ts)], t[i], side="right")) - 1
        fresh = j >= 0 and t[i] - ts[j] <= cfg.reacquire_age_s
        if st.live[i]:
            st.lost[i] += 1
        if fresh:
            st.x[i] = 0.0
            st.x[i, :dims] = snaps.xyz_m[i, j, :dims]
            st.p[i] = _initial_cov(max(float(snaps.var_m2[i, j]), 1e-6), dims, cfg)
        elif st.live[i]:
            pos = slice(0, dims)
            st.p[i, pos, :] = st.p[i, :, pos] = 0.0
            st.p[i, pos, pos] = np.eye(dims) * cfg.reopen_pos_sigma_m**2
        else:
            continue  # no track yet and no fix to start from
        st.live[i] = True
        st.t_last[i] = t[i]
        st.gated_run[i] = 0
        st.apart_run[i] = 0
        st.nis_e[i], st.nis_n[i] = adaptive.start(cfg.gate_sigma)
        st.scale[i] = 1.0
        started[i] = True
    return started


def _predict(st: _State, dt: np.ndarray, dims: int, cfg: TrackConfig,
             scale: np.ndarray | None = None) -> None:
    """Predict every live track by dt (T,) seconds, the process noise times ``scale`` (T,);
    a gap over max_dt_s restarts the velocity."""
    long_gap = dt > cfg.max_dt_s
    if long_gap.any():
        v = slice(dims, st.x.shape[1])
        st.x[long_gap, v] = 0.0
        st.p[long_gap, v, :] = 0.0
        st.p[long_gap, :, v] = 0.0
        rest = np.arange(dims, st.x.shape[1])
        st.p[np.ix_(long_gap, rest, rest)] = _initial_cov(1.0, dims, cfg)[dims:, dims:]
    f, q = cfg.transition(np.minimum(dt, cfg.max_dt_s), dims, scale)
    st.x = (f @ st.x[:, :, None])[:, :, 0]
    p = f @ st.p @ f.transpose(0, 2, 1) + q
    st.p = 0.5 * (p + p.transpose(0, 2, 1))


def _ranges(x: np.ndarray, anchors: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (r (T, K) distances, u (T, K, dims) unit vectors anchor -> position)."""
    diff = x[:, None, :dims] - anchors[None, :, :]
    r = np.maximum(np.sqrt((diff * diff).sum(-1)), 1e-9)
    return r, diff / r[..., None]


def _huber_var(y: np.ndarray, hph: np.ndarray, var: np.ndarray, cfg: TrackConfig) -> np.ndarray:
    """Return the Huber-weighted measurement variance r / w, iterated to its fixed point."""
    r = var.copy()
    if cfg.huber_k <= 0:
        return r
    k_sd = cfg.huber_k * np.sqrt(var)
    for _ in range(cfg.huber_iters):
        e = np.abs(y) * r / (hph + r)  # residual of the updated state (linearized)
        w = np.minimum(1.0, k_sd / np.maximum(e, 1e-12))
        r = var / w
    return r


def _scalar_update(st: _State, anchors: np.ndarray, coef: np.ndarray, z: np.ndarray,
                   var: np.ndarray, valid: np.ndarray, dims: int, cfg: TrackConfig
                   ) -> tuple[np.ndarray, ...]:
    """Update the tracks with one scalar measurement each (where ``valid``).

    coef (T, K); z, var (T,). Returns (innovation y, its variance S, rejected, used), (T,).
    """
    diff = st.x[:, None, :dims] - anchors[None, :, :]
    r = np.sqrt((diff * diff).sum(-1))
    hp = ((coef / np.maximum(r, 1e-9))[:, :, None] * diff).sum(1)
    pht = (st.p[:, :, :dims] @ hp[:, :, None])[:, :, 0]
    hph = (hp * pht[:, :dims]).sum(-1)
    y = z - (coef * r).sum(-1)
    s = hph + var
    rejected = valid & (y * y > cfg.gate_sigma**2 * s)
    used = valid & ~rejected
    r_w = _huber_var(y, hph, var, cfg)
    gain = pht * np.where(used, 1.0 / (hph + r_w), 0.0)[:, None]
    st.x = st.x + gain * y[:, None]
    st.p = st.p - gain[:, :, None] * pht[:, None, :]
    return y, s, rejected, used


def _nlos_keep(st: _State, anchors: np.ndarray, toa: np.ndarray, var: np.ndarray,
               heard: np.ndarray, dims: int, cfg: TrackConfig) -> np.ndarray:
    """Return (T, K) the heard anchors that are not late beyond the one-sided NLOS gate."""
    if cfg.nlos_sigma <= 0:
        return heard
    r, u = _ranges(st.x, anchors, dims)
    e = np.where(heard, toa - r, np.nan)
    spread = np.einsum("tkd,tde,tke->tk", u, st.p[:, :dims, :dims], u) + var
    with np.errstate(all="ignore"):
        offset = np.nanmedian(np.where(heard.sum(1, keepdims=True) > 0, e, 0.0), axis=1)
    late = heard & (e - offset[:, None] > cfg.nlos_sigma * np.sqrt(np.maximum(spread, 1e-12)))
    return heard & ~late


def _frame_measurements(toa: np.ndarray, var: np.ndarray, keep: np.ndarray
                        ) -> tuple[np.ndarray, ...]:
    """Return the frame's whitened reference pairs and their raw form.

    toa, var, keep (T, K). Returns coef_w (T, M, K), z_w (T, M), valid (T, M), ref (T,),
    b (T, M) (-1 padding), coef (T, M, K), z (T, M), var_pair (T, M); M = K - 1.
    """
    t_count, k_count = toa.shape
    m = max(k_count - 1, 1)
    ref = np.where(keep.any(1), np.argmax(keep, axis=1), -1)
    other = keep & (np.arange(k_count)[None, :] != ref[:, None])
    # the other anchors, in survey order, packed to the front of M slots
    rank = np.cumsum(other, axis=1) - 1
    rows, cols = np.nonzero(other)
    b = np.full((t_count, m), -1, dtype=np.int64)
    b[rows, rank[rows, cols]] = cols
    valid = (b >= 0) & (ref[:, None] >= 0)
    tr = np.arange(t_count)[:, None]
    safe_b, safe_ref = np.maximum(b, 0), np.maximum(ref, 0)
    v_ref = var[np.arange(t_count), safe_ref]
    z = np.where(valid, toa[tr, safe_b] - toa[np.arange(t_count), safe_ref][:, None], 0.0)
    var_pair = np.where(valid, var[tr, safe_b] + v_ref[:, None], 1.0)
    coef = np.zeros((t_count, m, k_count))
    coef[rows, rank[rows, cols], cols] = 1.0
    vr, vc = np.nonzero(valid)
    coef[vr, vc, safe_ref[vr]] = -1.0
    cov = np.where(valid[:, :, None] & valid[:, None, :], v_ref[:, None, None], 0.0)
    cov += np.eye(m)[None] * np.where(valid, var[tr, safe_b], 1.0)[:, None, :]
    chol = np.linalg.cholesky(cov)
    z_w = np.linalg.solve(chol, z[..., None])[..., 0]
    coef_w = np.linalg.solve(chol, coef)
    return coef_w, z_w, valid, ref, b, coef, z, var_pair


def _validate(anchors_m: np.ndarray, t_s: np.ndarray, snaps: Snapshots, dims: int) -> np.ndarray:
    if dims not in (2, 3):
        raise TrackError(f"track: dims must be 2 or 3, got {dims!r}")
    a = np.asarray(anchors_m, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < dims or not np.isfinite(a[:, :dims]).all():
        raise TrackError(f"track: anchors_m must be finite (K, 3), got shape {a.shape}")
    if t_s.ndim != 2 or snaps.t_s.shape[0] != t_s.shape[0]:
        raise TrackError("track: epochs and snapshots must have one row per tag")
    return a[:, :dims]


def _snapshot_at_epochs(t_s: np.ndarray, snaps: Snapshots, dims: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Return (xyz (T, E, dims), var (T, E)) of the snapshot fix made at each epoch (NaN: none)."""
    xyz = np.full(t_s.shape + (dims,), np.nan)
    var = np.full(t_s.shape, np.nan)
    for i in range(len(t_s)):
        ts = snaps.t_s[i]
        n = int(np.isfinite(ts).sum())
        if not n:
            continue
        j = np.clip(np.searchsorted(ts[:n], t_s[i], side="left"), 0, n - 1)
        same = np.abs(ts[j] - t_s[i]) < 1e-6
        xyz[i, same] = snaps.xyz_m[i, j[same], :dims]
        var[i, same] = snaps.var_m2[i, j[same]]
    return xyz, var


def _apart(st: _State, snap_xyz: np.ndarray, snap_var: np.ndarray, live: np.ndarray,
           dims: int, cfg: TrackConfig) -> None:
    """Count the snapshot fixes in a row the live tracks disagree with."""
    if cfg.snapshot_gate_sigma <= 0:
        return
    fresh = live & np.isfinite(snap_var)
    d = st.x[:, :dims] - np.nan_to_num(snap_xyz)
    var = st.p.diagonal(axis1=1, axis2=2)[:, :dims].sum(1) + dims * np.nan_to_num(snap_var)
    far = fresh & ((d * d).sum(1) > cfg.snapshot_gate_sigma**2 * var)
    st.apart_run = np.where(fresh, np.where(far, st.apart_run + 1, 0), st.apart_run)


def _bounds(bounds_m: tuple[np.ndarray, np.ndarray] | None, dims: int
            ) -> tuple[np.ndarray, np.ndarray]:
    if bounds_m is None:
        return np.full(dims, -np.inf), np.full(dims, np.inf)
    return np.asarray(bounds_m[0], float)[:dims], np.asarray(bounds_m[1], float)[:dims]


def _pairs_ok(pairs: PairEpochs) -> np.ndarray:
    """Return (T, E) True where a logged sample is usable (anchors, finite z, var > 0)."""
    return ((pairs.a >= 0) & (pairs.b >= 0) & np.isfinite(pairs.z_m)
            & np.isfinite(pairs.var_m2) & (pairs.var_m2 > 0))


def _kernel_params(cfg: TrackConfig, dims: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (psd (dims,), damping (dims,), fpar, ipar) of the compiled loop (kernel.py)."""
    from workbench.tracks import kernel  # imports numba: only when a track runs

    fpar = np.zeros(kernel.N_FPAR)
    fpar[[kernel.F_GATE, kernel.F_HUBER_K, kernel.F_SNAP_GATE, kernel.F_LOST_VAR,
          kernel.F_REACQ_AGE, kernel.F_VEL_VAR, kernel.F_ACC_VAR, kernel.F_REOPEN_VAR,
          kernel.F_MAX_DT, kernel.F_NLOS]] = (
        cfg.gate_sigma, cfg.huber_k, cfg.snapshot_gate_sigma, cfg.lost_sigma_m**2,
        cfg.reacquire_age_s, cfg.init_vel_sigma_m_s**2, cfg.init_acc_sigma_m_s2**2,
        cfg.reopen_pos_sigma_m**2, cfg.max_dt_s, cfg.nlos_sigma)
    fpar[[kernel.F_ADAPT_TAU, kernel.F_ADAPT_MIN, kernel.F_ADAPT_MAX, kernel.F_CHI2_CAP,
          kernel.F_ADAPT_START]] = (
        cfg.adapt_tau_s if cfg.adaptive else 0.0, cfg.adapt_min, cfg.adapt_max,
        adaptive.capped_chi2_mean(cfg.gate_sigma), adaptive.start(cfg.gate_sigma)[0])
    ipar = np.zeros(3, np.int64)
    ipar[[kernel.I_ORDER, kernel.I_HUBER_ITERS, kernel.I_RESET_AFTER]] = (
        order(cfg.model), cfg.huber_iters, cfg.reset_after)
    return (axis_psd(dims, cfg.level, cfg.vertical_psd_ratio),
            axis_damping(dims, cfg.damping_s, cfg.vertical_damping_s, cfg.model), fpar, ipar)


def _state_outputs(t_count: int, e_count: int, nx: int) -> tuple[np.ndarray, ...]:
    """Return the compiled loop's state outputs, NaN / 0 / False: x, p, x_pred, p_pred, dt,
    segment, live, lost."""
    out_x = np.full((t_count, e_count, nx), np.nan)
    out_p = np.full((t_count, e_count, nx, nx), np.nan)
    return (out_x, out_p, np.full_like(out_x, np.nan), np.full_like(out_p, np.nan),
            np.zeros((t_count, e_count)), np.zeros((t_count, e_count), bool),
            np.zeros((t_count, e_count), bool), np.zeros(t_count, np.int64))


def _snapshot_args(epochs_t_s: np.ndarray, snaps: Snapshots, dims: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return the compiled loop's snapshot arrays: snap_t, snap_xyz, snap_var, at_xyz, at_var."""
    f64 = np.ascontiguousarray
    at_xyz, at_var = _snapshot_at_epochs(epochs_t_s, snaps, dims)
    return (f64(snaps.t_s, float), f64(snaps.xyz_m[..., :dims], float), f64(snaps.var_m2, float),
            f64(at_xyz), f64(at_var))


def _compiled_pairs(anchors: np.ndarray, pairs: PairEpochs, snaps: Snapshots, dims: int,
                    cfg: TrackConfig, bounds: tuple[np.ndarray, np.ndarray],
                    carry: TrackCarry) -> TrackResult:
    """Return run_track's result over logged samples from the compiled loop (kernel.py)."""
    from workbench.tracks import kernel  # imports numba: only when a track runs

    t_count, e_count = pairs.t_s.shape
    ok = _pairs_ok(pairs)
    state = _state_outputs(t_count, e_count, order(cfg.model) * dims)
    out_x, out_p, out_xp, out_pp, dt_all, segment, live, lost = state
    innov, sig = np.full((t_count, e_count), np.nan), np.full((t_count, e_count), np.nan)
    rej = np.zeros((t_count, e_count), bool)
    q_scale = np.full((t_count, e_count), np.nan)
    f64 = np.ascontiguousarray
    kernel.pair_track(
        f64(anchors), f64(pairs.t_s, float), f64(np.where(ok, pairs.a, 0), np.int64),
        f64(np.where(ok, pairs.b, 0), np.int64), f64(np.where(ok, pairs.z_m, 0.0), float),
        f64(np.where(ok, pairs.var_m2, 1.0), float), f64(ok),
        *_snapshot_args(pairs.t_s, snaps, dims), *bounds, *_kernel_params(cfg, dims),
        carry.x, carry.p, carry.flt, carry.ints, out_x, out_p, out_xp, out_pp, dt_all, segment,
        live, innov, sig, rej, lost, q_scale)
    valid = live & ok
    return TrackResult(out_x, out_p, out_xp, out_pp, dt_all, segment, live,
                       np.where(valid, pairs.a, -1)[..., None],
                       np.where(valid, pairs.b, -1)[..., None],
                       np.where(valid, innov, np.nan)[..., None],
                       np.where(valid, sig, np.nan)[..., None], (rej & valid)[..., None], lost,
                       np.zeros((t_count, e_count, 0)), q_scale)


def _compiled_frames(anchors: np.ndarray, frames: FrameEpochs, snaps: Snapshots, dims: int,
                     cfg: TrackConfig, bounds: tuple[np.ndarray, np.ndarray],
                     carry: TrackCarry) -> TrackResult:
    """Return run_track's result over frames from the compiled loop (kernel.py)."""
    from workbench.tracks import kernel  # imports numba: only when a track runs

    t_count, e_count = frames.t_s.shape
    m = max(len(anchors) - 1, 1)
    state = _state_outputs(t_count, e_count, order(cfg.model) * dims)
    out_x, out_p, out_xp, out_pp, dt_all, segment, live, lost = state
    pa, pb = np.full((t_count, e_count, m), -1), np.full((t_count, e_count, m), -1)
    innov, sig = np.full((t_count, e_count, m), np.nan), np.full((t_count, e_count, m), np.nan)
    rej = np.zeros((t_count, e_count, m), bool)
    q_scale = np.full((t_count, e_count), np.nan)
    f64 = np.ascontiguousarray
    args = (f64(anchors), f64(frames.t_s, float), f64(frames.toa_m, float),
            f64(frames.var_m2, float), *_snapshot_args(frames.t_s, snaps, dims), *bounds)
    psd, damping, fpar, ipar = _kernel_params(cfg, dims)
    if cfg.model is not MotionModel.IMM:
        kernel.frame_track(*args, psd, damping, fpar, ipar, carry.x, carry.p, carry.flt,
                           carry.ints, out_x, out_p, out_xp, out_pp,
                           dt_all, segment, live, pa, pb, innov, sig, rej, lost, q_scale)
        return TrackResult(out_x, out_p, out_xp, out_pp, dt_all, segment, live, pa, pb, innov,
                           sig, rej, lost, np.zeros((t_count, e_count, 0)), q_scale)
    psd2 = np.stack([psd, axis_psd(dims, cfg.imm_psd_high, cfg.vertical_psd_ratio)])
    imm_par = np.array([cfg.imm_to_high_per_s, cfg.imm_to_low_per_s, cfg.imm_init_high])
    prob = np.full((t_count, e_count, 2), np.nan)
    kernel.imm_frame_track(*args, psd2, damping, fpar, ipar, imm_par, carry.x, carry.p,
                           carry.flt, carry.ints, carry.model_x, carry.model_p, carry.mu,
                           out_x, out_p, out_xp,
                           out_pp, dt_all, segment, live, pa, pb, innov, sig, rej, lost, prob)
    return TrackResult(out_x, out_p, out_xp, out_pp, dt_all, segment, live, pa, pb, innov,
                       sig, rej, lost, prob, np.where(live, 1.0, np.nan))


def _measure_frame(st: _State, anchors: np.ndarray, toa_raw: np.ndarray, var_raw: np.ndarray,
                   live: np.ndarray, x_pred: np.ndarray, dims: int, cfg: TrackConfig,
                   out: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Update the live tracks with one frame each; fill the pair slots ``out`` (pa, pb,
    innovation, sigma, rejected; (T, M) each); return (used_any, gated_any, log-likelihood,
    the sum of the capped normalized innovations squared, their count), (T,) each.
    toa_raw, var_raw (T, K) the frame; x_pred (T, nx) the prediction."""
    pa, pb, innov, sig, rej = out
    t_count, m = pa.shape
    heard = live[:, None] & np.isfinite(toa_raw)
    toa = np.nan_to_num(toa_raw)
    keep = _nlos_keep(st, anchors, toa, var_raw, heard, dims, cfg)
    coef_w, z_w, valid, ref, b, coef, z, var_pair = _frame_measurements(
        toa, np.where(heard, var_raw, 1.0), keep)
    r, u = _ranges(st.x, anchors, dims)
    innov[:] = np.where(valid, z - (coef * r[:, None, :]).sum(-1), np.nan)
    hp = np.einsum("tmk,tkd->tmd", coef, u)
    hph = np.einsum("tmd,tde,tme->tm", hp, st.p[:, :dims, :dims], hp)
    sig[:] = np.where(valid, np.sqrt(hph + var_pair), np.nan)
    pa[:] = np.where(valid, ref[:, None], -1)
    pb[:] = b
    late = heard & ~keep
    used_any = np.zeros(t_count, bool)
    gated_any = late.any(1)
    loglik, nis, count = np.zeros(t_count), np.zeros(t_count), np.zeros(t_count)
    for j in range(m):
        ok = valid[:, j] & live
        y, s_var, g, used = _scalar_update(st, anchors, coef_w[:, j], z_w[:, j],
                                           np.ones(t_count), ok, dims, cfg)
        rej[:, j] = g | (valid[:, j] & late[np.arange(t_count), np.maximum(ref, 0)])
        used_any |= used
        gated_any |= g
        loglik += imm.log_likelihood(y, s_var, ok, cfg.gate_sigma)
        nis += _capped_nis(y, s_var, ok, cfg)
        count += ok
    # a late anchor is rejected with the pair it would have made with the reference
    lr, lc = np.nonzero(late)
    for i, c in zip(lr.tolist(), lc.tolist()):
        slot = np.flatnonzero(pa[i] < 0)
        if slot.size:
            ref_i = max(int(ref[i]), 0)
            pa[i, slot[0]], pb[i, slot[0]] = ref_i, c
            rej[i, slot[0]] = True
            r_i, _ = _ranges(x_pred[i][None], anchors, dims)
            innov[i, slot[0]] = (toa_raw[i, c] - toa_raw[i, ref_i]) - (r_i[0, c] - r_i[0, ref_i])
    return used_any, gated_any, loglik, nis, count


def _capped_nis(y: np.ndarray, s_var: np.ndarray, valid: np.ndarray, cfg: TrackConfig
                ) -> np.ndarray:
    """Return (T,) min(y^2 / S, gate_sigma^2) where ``valid``, else 0 (adaptive.py)."""
    return np.where(valid, np.minimum(y * y / s_var, cfg.gate_sigma**2), 0.0)


def _measure_pair(st: _State, anchors: np.ndarray, coef: np.ndarray, z: np.ndarray,
                  var: np.ndarray, valid: np.ndarray, a: np.ndarray, b: np.ndarray,
                  dims: int, cfg: TrackConfig, out: tuple[np.ndarray, ...]
                  ) -> tuple[np.ndarray, ...]:
    """Update the tracks ``valid`` with one logged sample each (coef (T, K), z, var (T,));
    fill ``out`` (pa, pb, innovation, sigma, rejected; (T, 1) each); return as
    :func:`_measure_frame`."""
    pa, pb, innov, sig, rej = out
    y, s_var, g, used = _scalar_update(st, anchors, coef, z, var, valid, dims, cfg)
    innov[:, 0] = np.where(valid, y, np.nan)
    sig[:, 0] = np.where(valid, np.sqrt(s_var), np.nan)
    pa[:, 0], pb[:, 0] = np.where(valid, a, -1), np.where(valid, b, -1)
    rej[:, 0] = g
    return (used, g, imm.log_likelihood(y, s_var, valid, cfg.gate_sigma),
            _capped_nis(y, s_var, valid, cfg), valid.astype(float))


@dataclass
class _Models:
    """The IMM's per-model estimates of T tracks: x (2, T, nx), p (2, T, nx, nx), mu (T, 2)."""

    x: np.ndarray
    p: np.ndarray
    mu: np.ndarray


def _imm_epoch(st: _State, models: _Models, started: np.ndarray, live: np.ndarray,
               dt: np.ndarray, dims: int, cfg: TrackConfig,
               measure: Callable[[_State, tuple[np.ndarray, ...]], tuple[np.ndarray, ...]],
               out: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run one IMM epoch (imm.py) on the live tracks: mix, predict and update both models,
    new probabilities, combined estimate into ``st``. Returns the combined prediction
    (x (T, nx), p (T, nx, nx)) and the probabilities before the update (T, 2); the pair
    slots ``out`` and (used_any, gated_any) are those of the model more probable a priori.
    """
    models.x[:, started], models.p[:, started] = st.x[started], st.p[started]
    models.mu[started] = (1.0 - cfg.imm_init_high, cfg.imm_init_high)
    c, x0, p0 = imm.mix(models.mu, models.x, models.p,
                        imm.transition_matrix(dt, cfg.imm_to_high_per_s, cfg.imm_to_low_per_s))
    bufs, flags, loglik = [], [], np.zeros((2, len(dt)))
    xp, pp = np.empty_like(x0), np.empty_like(p0)
    for j, psd in enumerate((cfg.imm_psd_low, cfg.imm_psd_high)):
        mst = replace(st, x=np.where(live[:, None], x0[j], models.x[j]),
                      p=np.where(live[:, None, None], p0[j], models.p[j]))
        _predict(mst, dt, dims, replace(cfg, model=MotionModel.CV, psd=psd))
        xp[j], pp[j] = mst.x, mst.p
        buf = tuple(np.empty_like(o) for o in out)
        used, gated, loglik[j], _, _ = measure(mst, buf)
        bufs.append(buf)
        flags.append((used, gated))
        models.x[j], models.p[j] = mst.x, mst.p
    models.mu = np.where(live[:, None], imm.probabilities(c, loglik), models.mu)
    st.x, st.p = imm.combine(models.mu, models.x, models.p)
    high = c[:, 1] > c[:, 0]
    for o, b0, b1 in zip(out, *bufs):
        o[:] = np.where(high.reshape((-1,) + (1,) * (o.ndim - 1)), b1, b0)
    used_any = np.where(high, flags[1][0], flags[0][0])
    gated_any = np.where(high, flags[1][1], flags[0][1])
    x_pred, p_pred = imm.combine(c, xp, pp)
    return x_pred, p_pred, np.stack([used_any, gated_any])


def run_track(anchors_m: np.ndarray, epochs: PairEpochs | FrameEpochs, snaps: Snapshots,
              *, dims: int = 3, cfg: TrackConfig | None = None,
              bounds_m: tuple[np.ndarray, np.ndarray] | None = None,
              compiled: bool = True, carry: TrackCarry | None = None) -> TrackResult:
    """Return the causal track of T tags over their epochs (see the module docstring).

    anchors_m (K, 3) metres; ``epochs`` one sample or one frame per epoch; ``snaps`` the
    snapshot fixes to start and reacquire from; ``bounds_m`` (low (3,), high (3,)): a
    track that leaves them is lost. ``compiled``: run the compiled loop
    (workbench/tracks/kernel.py), logged samples or frames; False runs the numpy lockstep
    loop, its reference. The IMM (``model = "imm"``) over logged samples runs the numpy loop.
    ``carry``: each tag's state from the call over the epochs before these (updated; the
    compiled loops only), so a track runs on in consecutive calls as in one.
    """
    cfg = cfg or TrackConfig()
    anchors = _validate(anchors_m, epochs.t_s, snaps, dims)
    is_imm = cfg.model is MotionModel.IMM
    nx = order(cfg.model) * dims
    t_count = epochs.t_s.shape[0]
    fresh = carry is None
    carry = TrackCarry.start(t_count, nx, cfg) if carry is None else carry
    if carry.x.shape != (t_count, nx):
        raise TrackError(f"track: a carry of shape {carry.x.shape} for {t_count} tags of "
                         f"{nx} states")
    if compiled and not is_imm and isinstance(epochs, PairEpochs):
        return _compiled_pairs(anchors, epochs, snaps, dims, cfg, _bounds(bounds_m, dims),
                               carry)
    if compiled and isinstance(epochs, FrameEpochs):
        return _compiled_frames(anchors, epochs, snaps, dims, cfg, _bounds(bounds_m, dims),
                                carry)
    if not fresh:
        raise TrackError("track: a carried state needs the compiled loop (compiled=True; "
                         "not the IMM over logged samples)")
    e_count = epochs.t_s.shape[1]
    k_count = len(anchors)
    frames = epochs if isinstance(epochs, FrameEpochs) else None
    pairs = epochs if isinstance(epochs, PairEpochs) else None
    m = max(k_count - 1, 1) if frames is not None else 1
    st = _State(np.zeros((t_count, nx)), np.tile(np.eye(nx), (t_count, 1, 1)),
                np.zeros(t_count, bool), np.full(t_count, np.nan), np.zeros(t_count, np.int64),
                np.zeros(t_count, np.int64), np.zeros(t_count, np.int64), np.zeros(t_count),
                np.zeros(t_count), np.ones(t_count))
    models = _Models(np.zeros((2, t_count, nx)), np.tile(np.eye(nx), (2, t_count, 1, 1)),
                     np.tile([1.0 - cfg.imm_init_high, cfg.imm_init_high], (t_count, 1)))
    snap_xyz, snap_var = _snapshot_at_epochs(epochs.t_s, snaps, dims)
    low, high = _bounds(bounds_m, dims)
    out_x, out_xp = np.full((t_count, e_count, nx), np.nan), np.full((t_count, e_count, nx), np.nan)
    out_p = np.full((t_count, e_count, nx, nx), np.nan)
    out_pp = np.full_like(out_p, np.nan)
    dt_all = np.zeros((t_count, e_count))
    segment, live_all = np.zeros((t_count, e_count), bool), np.zeros((t_count, e_count), bool)
    pa, pb = np.full((t_count, e_count, m), -1), np.full((t_count, e_count, m), -1)
    innov, sig = np.full((t_count, e_count, m), np.nan), np.full((t_count, e_count, m), np.nan)
    rej = np.zeros((t_count, e_count, m), bool)
    prob = np.full((t_count, e_count, 2 if is_imm else 0), np.nan)
    q_scale = np.full((t_count, e_count), np.nan)
    eye_k = np.eye(k_count)
    if pairs is not None:
        ok = _pairs_ok(pairs)
        pair_a, pair_b = np.where(ok, pairs.a, 0), np.where(ok, pairs.b, 0)
        pair_z, pair_var = np.where(ok, pairs.z_m, 0.0), np.where(ok, pairs.var_m2, 1.0)
    for k in range(e_count):
        t = epochs.t_s[:, k]
        present = np.isfinite(t)
        pos_var = st.p.diagonal(axis1=1, axis2=2)[:, :dims].sum(1)
        outside = ((st.x[:, :dims] < low) | (st.x[:, :dims] > high)).any(1)
        need = present & (~st.live | (st.gated_run >= cfg.reset_after) | outside
                          | (st.apart_run >= cfg.reset_after) | (pos_var > cfg.lost_sigma_m**2))
        if need.any():
            segment[:, k] = _acquire(st, need, t, snaps, dims, cfg)
        live = present & st.live
        if not live.any():
            continue
        dt = np.where(live, t - np.where(np.isfinite(st.t_last), st.t_last, t), 0.0)
        out_k = (pa[:, k], pb[:, k], innov[:, k], sig[:, k], rej[:, k])
        if frames is not None:
            def measure(s: _State, o: tuple[np.ndarray, ...], k: int = k,
                        live: np.ndarray = live) -> tuple[np.ndarray, ...]:
                return _measure_frame(s, anchors, frames.toa_m[:, k], frames.var_m2[:, k],
                                      live, s.x.copy(), dims, cfg, o)
        else:
            def measure(s: _State, o: tuple[np.ndarray, ...], k: int = k,
                        live: np.ndarray = live) -> tuple[np.ndarray, ...]:
                a_i, b_i = pair_a[:, k], pair_b[:, k]
                return _measure_pair(s, anchors, eye_k[b_i] - eye_k[a_i], pair_z[:, k],
                                     pair_var[:, k], live & ok[:, k], a_i, b_i, dims, cfg, o)
        if is_imm:
            out_xp[:, k], out_pp[:, k], flags = _imm_epoch(st, models, segment[:, k], live, dt,
                                                           dims, cfg, measure, out_k)
            used_any, gated_any = flags
            prob[:, k] = models.mu
        else:
            # a gap that restarts the velocity restarts the level: the innovations before it
            # say nothing about the motion after it
            gap = live & (dt > cfg.max_dt_s)
            st.scale[gap] = 1.0
            st.nis_e[gap], st.nis_n[gap] = adaptive.start(cfg.gate_sigma)
            _predict(st, dt, dims, cfg, st.scale)
            out_xp[:, k], out_pp[:, k] = st.x, st.p
            used_any, gated_any, _, nis, count = measure(st, out_k)
            if cfg.adaptive:
                e, n, lam = adaptive.step(st.nis_e, st.nis_n, nis, count, dt, cfg.adapt_tau_s,
                                          cfg.gate_sigma, cfg.adapt_min, cfg.adapt_max)
                q_scale[:, k] = st.scale
                st.nis_e, st.nis_n = np.where(live, e, st.nis_e), np.where(live, n, st.nis_n)
                st.scale = np.where(live, lam, st.scale)
        q_scale[:, k] = np.where(np.isnan(q_scale[:, k]), 1.0, q_scale[:, k])
        dt_all[:, k] = dt
        st.gated_run = np.where(used_any, 0, st.gated_run + (gated_any & ~used_any))
        _apart(st, snap_xyz[:, k], snap_var[:, k], live, dims, cfg)
        st.t_last = np.where(live, t, st.t_last)
        out_x[:, k], out_p[:, k] = st.x, st.p
        live_all[:, k] = live
    for out in (out_x, out_p, out_xp, out_pp, prob, q_scale):
        out[~live_all] = np.nan
    return TrackResult(out_x, out_p, out_xp, out_pp, dt_all, segment, live_all, pa, pb, innov,
                       sig, rej, st.lost, prob, q_scale)

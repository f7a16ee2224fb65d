"""The compiled inner loops of the TDoA EKF: logged samples (one pair per epoch) and frames.

The same filter as the numpy lockstep loop of workbench/tracks/tdoa_ekf.py (start,
loss and reacquisition, prediction, Mahalanobis gate, Huber weights iterated within the
update, snapshot disagreement; for frames also the one-sided NLOS gate and the whitening of
the reference pairs), written per tag and per epoch for numba: the numpy loop pays about
150 us of call overhead per lockstep step, this one a few microseconds per epoch. The numpy
loop stays the reference; tests/workbench/tracks/test_kernel.py holds the two to 1e-12 m.
The motion model's formulas are those of workbench/tracks/motion.py, here per scalar dt.

Compiled on first call and cached beside this file (``cache=True``); importing this module
imports numba, so the callers import it only when they run a track.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from workbench.tracks import adaptive, imm

#: Layout of the float parameters array (``fpar``).
F_GATE, F_HUBER_K, F_SNAP_GATE, F_LOST_VAR, F_REACQ_AGE, F_VEL_VAR, F_ACC_VAR = range(7)
F_REOPEN_VAR, F_MAX_DT, F_NLOS = range(7, 10)
#: The adaptive process noise (workbench/tracks/adaptive.py): memory tau (0: off), the scale's
#: bounds, c(g) = E[min(chi2_1, g^2)] and the sums a track starts with.
F_ADAPT_TAU, F_ADAPT_MIN, F_ADAPT_MAX, F_CHI2_CAP, F_ADAPT_START = range(10, 15)
N_FPAR = 15
#: Layout of the integer parameters array (``ipar``).
I_ORDER, I_HUBER_ITERS, I_RESET_AFTER = range(3)
#: Layout of a track's carried state (tdoa_ekf.TrackCarry): floats ``c_flt`` (T, 4) and
#: integers ``c_int`` (T, 3), what a loop needs to resume a tag where it stopped.
C_T_LAST, C_NIS_E, C_NIS_N, C_LAM = range(4)
C_LIVE, C_GATED_RUN, C_APART_RUN = range(3)


@njit(cache=True)
def _g3(x: float) -> float:
    if x < 1e-2:
        out = 0.0
        fact = 2.0
        for n in range(3, 10):
            fact *= n
            out += (-1.0) ** (n + 1) * (2.0 ** (n - 1) - 2.0) / fact * x**n
        return out
    return x + 2.0 * math.expm1(-x) - 0.5 * math.expm1(-2.0 * x)


@njit(cache=True)
def _axis(dt: float, m: int, damping_s: float, f: np.ndarray, qn: np.ndarray) -> None:
    """Fill per-axis F (m, m) and Q / q (m, m) for interval dt (motion.py)."""
    f[:] = 0.0
    qn[:] = 0.0
    if damping_s > 0:
        beta = 1.0 / damping_s
        x = beta * dt
        one_e = -math.expm1(-x)
        one_e2 = -math.expm1(-2.0 * x)
        f[0, 0] = 1.0
        f[0, 1] = one_e / beta
        f[1, 1] = 1.0 - one_e
        qn[0, 0] = _g3(x) / beta**3
        qn[0, 1] = one_e**2 / (2.0 * beta**2)
        qn[1, 0] = qn[0, 1]
        qn[1, 1] = one_e2 / (2.0 * beta)
        return
    facts = np.array([1.0, 1.0, 2.0, 6.0, 24.0, 120.0])
    for i in range(m):
        for k in range(i, m):
            f[i, k] = dt ** (k - i) / facts[k - i]
    for i in range(m):
        for k in range(m):
            power = (m - 1 - i) + (m - 1 - k)
            coef = 1.0 / (facts[m - 1 - i] * facts[m - 1 - k] * (power + 1))
            qn[i, k] = coef * dt ** (power + 1)


@njit(cache=True)
def _predict(x: np.ndarray, p: np.ndarray, dt: float, dims: int, m: int, psd: np.ndarray,
             damping: np.ndarray, fpar: np.ndarray, fa: np.ndarray, qa: np.ndarray,
             f: np.ndarray, tmp: np.ndarray) -> None:
    """Predict x (nx,), p (nx, nx) in place by dt; a gap over max_dt restarts the velocity."""
    nx = m * dims
    if dt > fpar[F_MAX_DT]:
        for i in range(dims, nx):
            x[i] = 0.0
            for j in range(nx):
                p[i, j] = 0.0
                p[j, i] = 0.0
        for i in range(dims, nx):
            p[i, i] = fpar[F_VEL_VAR] if i < 2 * dims else fpar[F_ACC_VAR]
        dt = fpar[F_MAX_DT]
    f[:] = 0.0
    for ax in range(dims):
        _axis(dt, m, damping[ax], fa, qa[ax])
        for i in range(m):
            for k in range(m):
                f[i * dims + ax, k * dims + ax] = fa[i, k]
    xn = np.zeros(nx)
    for i in range(nx):
        s = 0.0
        for j in range(nx):
            s += f[i, j] * x[j]
        xn[i] = s
    x[:] = xn
    for i in range(nx):  # tmp = F P
        for j in range(nx):
            s = 0.0
            for k in range(nx):
                s += f[i, k] * p[k, j]
            tmp[i, j] = s
    for i in range(nx):  # P = tmp F^T + Q
        for j in range(nx):
            s = 0.0
            for k in range(nx):
                s += tmp[i, k] * f[j, k]
            p[i, j] = s
    for ax in range(dims):
        for i in range(m):
            for k in range(m):
                p[i * dims + ax, k * dims + ax] += qa[ax, i, k] * psd[ax]
    for i in range(nx):
        for j in range(i + 1, nx):
            v = 0.5 * (p[i, j] + p[j, i])
            p[i, j] = v
            p[j, i] = v


@njit(cache=True)
def _apply(x: np.ndarray, p: np.ndarray, hp: np.ndarray, y: float, var: float, dims: int,
           fpar: np.ndarray, ipar: np.ndarray, pht: np.ndarray) -> tuple[float, bool]:
    """Gate, Huber-weight and apply one scalar update with position Jacobian hp (dims,) and
    innovation y; return (the innovation's variance, rejected)."""
    nx = x.shape[0]
    for i in range(nx):
        s = 0.0
        for d in range(dims):
            s += p[i, d] * hp[d]
        pht[i] = s
    hph = 0.0
    for d in range(dims):
        hph += hp[d] * pht[d]
    s_var = hph + var
    if y * y > fpar[F_GATE] ** 2 * s_var:
        return s_var, True
    r = var
    if fpar[F_HUBER_K] > 0:
        k_sd = fpar[F_HUBER_K] * math.sqrt(var)
        for _ in range(ipar[I_HUBER_ITERS]):
            e = abs(y) * r / (hph + r)
            w = min(1.0, k_sd / max(e, 1e-12))
            r = var / w
    g = 1.0 / (hph + r)
    for i in range(nx):
        x[i] += pht[i] * g * y
    for i in range(nx):
        for j in range(nx):
            p[i, j] -= pht[i] * g * pht[j]
    return s_var, False


@njit(cache=True)
def _update(x: np.ndarray, p: np.ndarray, anchors: np.ndarray, a: int, b: int, z: float,
            var: float, dims: int, fpar: np.ndarray, ipar: np.ndarray,
            pht: np.ndarray) -> tuple[float, float, bool]:
    """Update with ddiff z = |p - b| - |p - a|; return (innovation, its variance, rejected)."""
    hp = np.zeros(dims)
    ra = 0.0
    rb = 0.0
    for d in range(dims):
        ra += (x[d] - anchors[a, d]) ** 2
        rb += (x[d] - anchors[b, d]) ** 2
    ra = math.sqrt(ra)
    rb = math.sqrt(rb)
    ca = -1.0 / max(ra, 1e-9)
    cb = 1.0 / max(rb, 1e-9)
    for d in range(dims):
        hp[d] = ca * (x[d] - anchors[a, d]) + cb * (x[d] - anchors[b, d])
    y = z - (rb - ra)
    s_var, gated = _apply(x, p, hp, y, var, dims, fpar, ipar, pht)
    return y, s_var, gated


@njit(cache=True)
def _update_coef(x: np.ndarray, p: np.ndarray, anchors: np.ndarray, coef: np.ndarray,
                 z: float, dims: int, fpar: np.ndarray, ipar: np.ndarray,
                 pht: np.ndarray) -> tuple[bool, float, float]:
    """Update with the whitened z = sum_k coef_k |p - A_k| (unit variance); return
    (rejected, innovation, its variance)."""
    hp = np.zeros(dims)
    y = z
    for k in range(anchors.shape[0]):
        if coef[k] == 0.0:
            continue
        r = 0.0
        for d in range(dims):
            r += (x[d] - anchors[k, d]) ** 2
        r = math.sqrt(r)
        y -= coef[k] * r
        c = coef[k] / max(r, 1e-9)
        for d in range(dims):
            hp[d] += c * (x[d] - anchors[k, d])
    s_var, gated = _apply(x, p, hp, y, 1.0, dims, fpar, ipar, pht)
    return gated, y, s_var


@njit(cache=True)
def _capped_nis(y: float, s_var: float, gate: float) -> float:
    """Return min(y^2 / S, gate^2), one scalar's term of the adaptive level (adaptive.py)."""
    return min(y * y / s_var, gate**2)


@njit(cache=True)
def _adapt(e: float, n: float, nis: float, count: float, dt: float, fpar: np.ndarray
           ) -> tuple[float, float, float]:
    """Return (e, n, scale) after an epoch (adaptive.step); scale 1 where it is off."""
    if fpar[F_ADAPT_TAU] <= 0:
        return e, n, 1.0
    alpha = math.exp(-dt / fpar[F_ADAPT_TAU])
    e = alpha * e + nis
    n = alpha * n + count * fpar[F_CHI2_CAP]
    lam = min(max(e / n, fpar[F_ADAPT_MIN]), fpar[F_ADAPT_MAX])
    return e, n, math.floor(lam * adaptive.GRID + 0.5) / adaptive.GRID


@njit(cache=True)
def _loglik(y: float, s_var: float, gate: float) -> float:
    """Return the capped Gaussian log-likelihood of one innovation (imm.log_likelihood)."""
    return -0.5 * (min(y * y / s_var, gate**2) + math.log(2.0 * np.pi * s_var))


@njit(cache=True)
def _acquire(x: np.ndarray, p: np.ndarray, t: float, live: bool, snap_t: np.ndarray,
             snap_xyz: np.ndarray, snap_var: np.ndarray, n_snap: int, dims: int, m: int,
             fpar: np.ndarray) -> int:
    """Start or reacquire at time t; return 2 (from a fix), 1 (reopened) or 0 (no start)."""
    j = np.searchsorted(snap_t[:n_snap], t, side="right") - 1
    nx = m * dims
    if j >= 0 and t - snap_t[j] <= fpar[F_REACQ_AGE]:
        x[:] = 0.0
        x[:dims] = snap_xyz[j, :dims]
        p[:] = 0.0
        for d in range(dims):
            p[d, d] = max(snap_var[j], 1e-6)
        for i in range(dims, nx):
            p[i, i] = fpar[F_VEL_VAR] if i < 2 * dims else fpar[F_ACC_VAR]
        return 2
    if live:
        for i in range(dims):
            for k in range(nx):
                p[i, k] = 0.0
                p[k, i] = 0.0
            p[i, i] = fpar[F_REOPEN_VAR]
        return 1
    return 0


@njit(cache=True)
def _needs_start(x: np.ndarray, p: np.ndarray, live: bool, gated_run: int, apart_run: int,
                 low: np.ndarray, high: np.ndarray, dims: int, fpar: np.ndarray,
                 ipar: np.ndarray) -> bool:
    """Return True where the track must start or reacquire (lost by any of its criteria)."""
    pos_var = 0.0
    outside = False
    for d in range(dims):
        pos_var += p[d, d]
        outside = outside or x[d] < low[d] or x[d] > high[d]
    return (not live or gated_run >= ipar[I_RESET_AFTER] or outside
            or apart_run >= ipar[I_RESET_AFTER] or pos_var > fpar[F_LOST_VAR])


@njit(cache=True)
def _start(x: np.ndarray, p: np.ndarray, t: float, live: bool, i: int, k: int,
           snap_t: np.ndarray, snap_xyz: np.ndarray, snap_var: np.ndarray, n_snap: int,
           dims: int, m: int, fpar: np.ndarray, segment: np.ndarray, lost: np.ndarray) -> bool:
    """Start or reacquire tag i at epoch k (counting a loss, marking the segment); return
    False where there is nothing to start from."""
    if live:
        lost[i] += 1
    if _acquire(x, p, t, live, snap_t[i], snap_xyz[i], snap_var[i], n_snap, dims, m, fpar) == 0:
        return False
    segment[i, k] = True
    return True


@njit(cache=True)
def _apart(x: np.ndarray, p: np.ndarray, at_xyz: np.ndarray, at_var: float, apart_run: int,
           dims: int, fpar: np.ndarray) -> int:
    """Return the count of snapshot fixes in a row the track disagrees with, after this epoch's."""
    if not (fpar[F_SNAP_GATE] > 0 and np.isfinite(at_var)):
        return apart_run
    d2 = 0.0
    v = 0.0
    for d in range(dims):
        d2 += (x[d] - at_xyz[d]) ** 2
        v += p[d, d]
    v += dims * at_var
    return apart_run + 1 if d2 > fpar[F_SNAP_GATE] ** 2 * v else 0


@njit(cache=True)
def _resume_int(c_int: np.ndarray) -> tuple[bool, int, int]:
    """Return (live, gated_run, apart_run) of a tag's carried integers."""
    return c_int[C_LIVE] != 0, c_int[C_GATED_RUN], c_int[C_APART_RUN]


@njit(cache=True)
def _suspend(c_x: np.ndarray, c_p: np.ndarray, c_flt: np.ndarray, c_int: np.ndarray,
             x: np.ndarray, p: np.ndarray, live: bool, gated_run: int, apart_run: int,
             t_last: float, nis_e: float, nis_n: float, lam: float) -> None:
    """Store a tag's state where the next call resumes it (the carry's layout above)."""
    c_x[:] = x
    c_p[:] = p
    c_flt[C_T_LAST], c_flt[C_NIS_E], c_flt[C_NIS_N], c_flt[C_LAM] = t_last, nis_e, nis_n, lam
    c_int[C_LIVE], c_int[C_GATED_RUN], c_int[C_APART_RUN] = int(live), gated_run, apart_run


@njit(cache=True)
def pair_track(anchors: np.ndarray, t_s: np.ndarray, a: np.ndarray, b: np.ndarray,
               z: np.ndarray, var: np.ndarray, ok: np.ndarray, snap_t: np.ndarray,
               snap_xyz: np.ndarray, snap_var: np.ndarray, at_xyz: np.ndarray,
               at_var: np.ndarray, low: np.ndarray, high: np.ndarray, psd: np.ndarray,
               damping: np.ndarray, fpar: np.ndarray, ipar: np.ndarray, c_x: np.ndarray,
               c_p: np.ndarray, c_flt: np.ndarray, c_int: np.ndarray, out_x: np.ndarray,
               out_p: np.ndarray, out_xp: np.ndarray, out_pp: np.ndarray, out_dt: np.ndarray,
               segment: np.ndarray, live_all: np.ndarray, innov: np.ndarray,
               sig: np.ndarray, rej: np.ndarray, lost: np.ndarray, q_scale: np.ndarray) -> None:
    """Run the track of T tags over E epochs; fill the (T, E, ...) outputs (NaN-initialised).

    Arrays as in tdoa_ekf.run_track: t_s, a, b, z, var, ok (T, E); snap_t (T, F),
    snap_xyz (T, F, dims), snap_var (T, F); at_xyz (T, E, dims), at_var (T, E) the snapshot
    fix made at each epoch (NaN: none); psd, damping (dims,) per axis; q_scale (T, E) the
    adaptive factor on the process noise of each prediction. c_x (T, nx), c_p (T, nx, nx),
    c_flt (T, 4), c_int (T, 3): each tag's state to resume from, updated in place (a fresh
    track: tdoa_ekf.TrackCarry.start), so consecutive calls over consecutive epochs give
    one call's result.
    """
    dims = anchors.shape[1]
    m = ipar[I_ORDER]
    nx = m * dims
    fa, qa = np.zeros((m, m)), np.zeros((dims, m, m))
    f, tmp, pht = np.zeros((nx, nx)), np.zeros((nx, nx)), np.zeros(nx)
    for i in range(t_s.shape[0]):
        x, p = c_x[i].copy(), c_p[i].copy()
        live, gated_run, apart_run = _resume_int(c_int[i])
        t_last, nis_e, nis_n, lam = c_flt[i, 0], c_flt[i, 1], c_flt[i, 2], c_flt[i, 3]
        n_snap = 0
        while n_snap < snap_t.shape[1] and np.isfinite(snap_t[i, n_snap]):
            n_snap += 1
        for k in range(t_s.shape[1]):
            t = t_s[i, k]
            if not np.isfinite(t):
                continue
            if _needs_start(x, p, live, gated_run, apart_run, low, high, dims, fpar, ipar):
                if not _start(x, p, t, live, i, k, snap_t, snap_xyz, snap_var, n_snap, dims, m,
                              fpar, segment, lost):
                    continue
                live, t_last, gated_run, apart_run = True, t, 0, 0
                nis_e, nis_n, lam = fpar[F_ADAPT_START], fpar[F_ADAPT_START], 1.0
            if t - t_last > fpar[F_MAX_DT]:  # a velocity restart restarts the level
                nis_e, nis_n, lam = fpar[F_ADAPT_START], fpar[F_ADAPT_START], 1.0
            _predict(x, p, t - t_last, dims, m, psd * lam, damping, fpar, fa, qa, f, tmp)
            out_xp[i, k] = x
            out_pp[i, k] = p
            out_dt[i, k] = t - t_last
            q_scale[i, k] = lam
            nis, count = 0.0, 0.0
            if ok[i, k]:
                y, s_var, gated = _update(x, p, anchors, a[i, k], b[i, k], z[i, k],
                                          var[i, k], dims, fpar, ipar, pht)
                innov[i, k] = y
                sig[i, k] = math.sqrt(s_var)
                rej[i, k] = gated
                gated_run = gated_run + 1 if gated else 0
                nis, count = _capped_nis(y, s_var, fpar[F_GATE]), 1.0
            nis_e, nis_n, lam = _adapt(nis_e, nis_n, nis, count, t - t_last, fpar)
            apart_run = _apart(x, p, at_xyz[i, k], at_var[i, k], apart_run, dims, fpar)
            t_last = t
            out_x[i, k] = x
            out_p[i, k] = p
            live_all[i, k] = True
        _suspend(c_x[i], c_p[i], c_flt[i], c_int[i], x, p, live, gated_run, apart_run,
                 t_last, nis_e, nis_n, lam)


@njit(cache=True)
def _ranges(x: np.ndarray, anchors: np.ndarray, dims: int, r: np.ndarray,
            u: np.ndarray) -> None:
    """Fill r (K,) the distances and u (K, dims) the unit vectors anchor -> position."""
    for k in range(anchors.shape[0]):
        s = 0.0
        for d in range(dims):
            s += (x[d] - anchors[k, d]) ** 2
        r[k] = max(math.sqrt(s), 1e-9)
        for d in range(dims):
            u[k, d] = (x[d] - anchors[k, d]) / r[k]


@njit(cache=True)
def _nlos_keep(p: np.ndarray, toa: np.ndarray, var: np.ndarray, heard: np.ndarray,
               r: np.ndarray, u: np.ndarray, dims: int, fpar: np.ndarray,
               keep: np.ndarray) -> None:
    """Fill keep (K,): the heard anchors not late beyond the one-sided NLOS gate (tdoa_ekf)."""
    n_k = toa.shape[0]
    keep[:] = heard
    if fpar[F_NLOS] <= 0:
        return
    e = np.empty(n_k)
    n = 0
    for k in range(n_k):
        if heard[k]:
            e[n] = toa[k] - r[k]
            n += 1
    if n == 0:
        return
    srt = np.sort(e[:n])
    offset = srt[n // 2] if n % 2 else 0.5 * (srt[n // 2 - 1] + srt[n // 2])
    for k in range(n_k):
        if not heard[k]:
            continue
        spread = var[k]
        for d in range(dims):
            for c in range(dims):
                spread += u[k, d] * p[d, c] * u[k, c]
        if toa[k] - r[k] - offset > fpar[F_NLOS] * math.sqrt(max(spread, 1e-12)):
            keep[k] = False


@njit(cache=True)
def _frame_update(x: np.ndarray, p: np.ndarray, anchors: np.ndarray, toa: np.ndarray,
                  var: np.ndarray, heard: np.ndarray, dims: int, fpar: np.ndarray,
                  ipar: np.ndarray, pht: np.ndarray, pa: np.ndarray, pb: np.ndarray,
                  innov: np.ndarray, sig: np.ndarray, rej: np.ndarray
                  ) -> tuple[bool, bool, float, float, float]:
    """Update with one frame's reference pairs, whitened; fill the pair slots (M,); return
    (any measurement used, any rejected, the log-likelihood of the pairs, the sum of their
    capped normalized innovations squared, their count).

    toa, var, heard (K,) the frame's arrivals x c, their variances and which are finite.
    The pairs, their whitening by the Cholesky factor of R = diag(v_b) + v_ref 1 1^T and
    the slots of late anchors are those of tdoa_ekf's numpy loop.
    """
    n_k = anchors.shape[0]
    r, u = np.empty(n_k), np.empty((n_k, dims))
    _ranges(x, anchors, dims, r, u)
    keep = np.empty(n_k, np.bool_)
    _nlos_keep(p, toa, var, heard, r, u, dims, fpar, keep)
    ref = -1
    b = np.empty(n_k, np.int64)
    n_b = 0
    for k in range(n_k):
        if keep[k]:
            if ref < 0:
                ref = k
            else:
                b[n_b] = k
                n_b += 1
    gated_any = False
    for k in range(n_k):
        gated_any = gated_any or (heard[k] and not keep[k])
    used_any = False
    loglik = 0.0
    nis = 0.0
    if n_b > 0:
        v_ref = var[ref]
        chol = np.zeros((n_b, n_b))
        for j in range(n_b):  # Cholesky of v_ref 1 1^T + diag(v_b)
            for c in range(j + 1):
                s = v_ref + (var[b[j]] if c == j else 0.0)
                for q in range(c):
                    s -= chol[j, q] * chol[c, q]
                chol[j, c] = math.sqrt(s) if c == j else s / chol[c, c]
        z_w = np.zeros(n_b)
        coef_w = np.zeros((n_b, n_k))
        for j in range(n_b):  # forward substitution: z' = L^-1 z, c' = L^-1 c
            bj = b[j]
            hph = 0.0
            for d in range(dims):
                for c in range(dims):
                    hph += (u[bj, d] - u[ref, d]) * p[d, c] * (u[bj, c] - u[ref, c])
            innov[j] = (toa[bj] - toa[ref]) - (r[bj] - r[ref])
            sig[j] = math.sqrt(hph + var[bj] + v_ref)
            pa[j] = ref
            pb[j] = bj
            zj = toa[bj] - toa[ref]
            coef_w[j, bj] = 1.0
            coef_w[j, ref] = -1.0
            for q in range(j):
                zj -= chol[j, q] * z_w[q]
                for k in range(n_k):
                    coef_w[j, k] -= chol[j, q] * coef_w[q, k]
            z_w[j] = zj / chol[j, j]
            for k in range(n_k):
                coef_w[j, k] /= chol[j, j]
        for j in range(n_b):
            gated, y, s_var = _update_coef(x, p, anchors, coef_w[j], z_w[j], dims, fpar, ipar,
                                           pht)
            loglik += _loglik(y, s_var, fpar[F_GATE])
            nis += _capped_nis(y, s_var, fpar[F_GATE])
            rej[j] = gated
            used_any = used_any or not gated
            gated_any = gated_any or gated
    slot = n_b
    for c in range(n_k):  # a late anchor is rejected with the pair it would have made
        if heard[c] and not keep[c] and slot < pa.shape[0]:
            ref0 = max(ref, 0)
            pa[slot] = ref0
            pb[slot] = c
            rej[slot] = True
            innov[slot] = (toa[c] - toa[ref0]) - (r[c] - r[ref0])
            slot += 1
    return used_any, gated_any, loglik, nis, float(n_b)


@njit(cache=True)
def frame_track(anchors: np.ndarray, t_s: np.ndarray, toa: np.ndarray, var: np.ndarray,
                snap_t: np.ndarray, snap_xyz: np.ndarray, snap_var: np.ndarray,
                at_xyz: np.ndarray, at_var: np.ndarray, low: np.ndarray, high: np.ndarray,
                psd: np.ndarray, damping: np.ndarray, fpar: np.ndarray, ipar: np.ndarray,
                c_x: np.ndarray, c_p: np.ndarray, c_flt: np.ndarray, c_int: np.ndarray,
                out_x: np.ndarray, out_p: np.ndarray, out_xp: np.ndarray, out_pp: np.ndarray,
                out_dt: np.ndarray, segment: np.ndarray, live_all: np.ndarray,
                pa: np.ndarray, pb: np.ndarray, innov: np.ndarray, sig: np.ndarray,
                rej: np.ndarray, lost: np.ndarray, q_scale: np.ndarray) -> None:
    """Run the track of T tags over E frames; fill the outputs (NaN / -1 / False-initialised).

    toa, var (T, E, K) the frames' arrivals x c and variances (NaN: not heard); pa, pb,
    innov, sig, rej (T, E, M) the pair slots; the rest as :func:`pair_track`.
    """
    dims = anchors.shape[1]
    m = ipar[I_ORDER]
    nx = m * dims
    n_k = anchors.shape[0]
    fa, qa = np.zeros((m, m)), np.zeros((dims, m, m))
    f, tmp, pht = np.zeros((nx, nx)), np.zeros((nx, nx)), np.zeros(nx)
    heard = np.empty(n_k, np.bool_)
    for i in range(t_s.shape[0]):
        x, p = c_x[i].copy(), c_p[i].copy()
        live, gated_run, apart_run = _resume_int(c_int[i])
        t_last, nis_e, nis_n, lam = c_flt[i, 0], c_flt[i, 1], c_flt[i, 2], c_flt[i, 3]
        n_snap = 0
        while n_snap < snap_t.shape[1] and np.isfinite(snap_t[i, n_snap]):
            n_snap += 1
        for k in range(t_s.shape[1]):
            t = t_s[i, k]
            if not np.isfinite(t):
                continue
            if _needs_start(x, p, live, gated_run, apart_run, low, high, dims, fpar, ipar):
                if not _start(x, p, t, live, i, k, snap_t, snap_xyz, snap_var, n_snap, dims, m,
                              fpar, segment, lost):
                    continue
                live, t_last, gated_run, apart_run = True, t, 0, 0
                nis_e, nis_n, lam = fpar[F_ADAPT_START], fpar[F_ADAPT_START], 1.0
            if t - t_last > fpar[F_MAX_DT]:  # a velocity restart restarts the level
                nis_e, nis_n, lam = fpar[F_ADAPT_START], fpar[F_ADAPT_START], 1.0
            _predict(x, p, t - t_last, dims, m, psd * lam, damping, fpar, fa, qa, f, tmp)
            out_xp[i, k] = x
            out_pp[i, k] = p
            out_dt[i, k] = t - t_last
            q_scale[i, k] = lam
            for c in range(n_k):
                heard[c] = np.isfinite(toa[i, k, c])
            used_any, gated_any, _, nis, count = _frame_update(
                x, p, anchors, toa[i, k], var[i, k], heard, dims, fpar, ipar, pht, pa[i, k],
                pb[i, k], innov[i, k], sig[i, k], rej[i, k])
            nis_e, nis_n, lam = _adapt(nis_e, nis_n, nis, count, t - t_last, fpar)
            if used_any:
                gated_run = 0
            elif gated_any:
                gated_run += 1
            apart_run = _apart(x, p, at_xyz[i, k], at_var[i, k], apart_run, dims, fpar)
            t_last = t
            out_x[i, k] = x
            out_p[i, k] = p
            live_all[i, k] = True
        _suspend(c_x[i], c_p[i], c_flt[i], c_int[i], x, p, live, gated_run, apart_run,
                 t_last, nis_e, nis_n, lam)


@njit(cache=True)
def _moments(w: np.ndarray, xs: np.ndarray, ps: np.ndarray, x: np.ndarray,
             p: np.ndarray) -> None:
    """Fill x (nx,), p (nx, nx) with the moments of the mixture sum_i w_i N(xs_i, ps_i)."""
    nx = x.shape[0]
    x[:] = 0.0
    p[:] = 0.0
    for i in range(xs.shape[0]):
        for a in range(nx):
            x[a] += w[i] * xs[i, a]
    for i in range(xs.shape[0]):
        for a in range(nx):
            for b in range(nx):
                p[a, b] += w[i] * (ps[i, a, b] + (xs[i, a] - x[a]) * (xs[i, b] - x[b]))
    for a in range(nx):
        for b in range(a + 1, nx):
            v = 0.5 * (p[a, b] + p[b, a])
            p[a, b] = v
            p[b, a] = v


@njit(cache=True)
def imm_frame_track(anchors: np.ndarray, t_s: np.ndarray, toa: np.ndarray, var: np.ndarray,
                    snap_t: np.ndarray, snap_xyz: np.ndarray, snap_var: np.ndarray,
                    at_xyz: np.ndarray, at_var: np.ndarray, low: np.ndarray, high: np.ndarray,
                    psd: np.ndarray, damping: np.ndarray, fpar: np.ndarray, ipar: np.ndarray,
                    imm_par: np.ndarray, c_x: np.ndarray, c_p: np.ndarray,
                    c_flt: np.ndarray, c_int: np.ndarray, c_xm: np.ndarray, c_pm: np.ndarray,
                    c_mu: np.ndarray, out_x: np.ndarray, out_p: np.ndarray,
                    out_xp: np.ndarray, out_pp: np.ndarray, out_dt: np.ndarray,
                    segment: np.ndarray, live_all: np.ndarray, pa: np.ndarray, pb: np.ndarray,
                    innov: np.ndarray, sig: np.ndarray, rej: np.ndarray, lost: np.ndarray,
                    prob: np.ndarray) -> None:
    """Run the IMM track (workbench/tracks/imm.py) of T tags over E frames: as
    :func:`frame_track`, with psd (2, dims) the two models' densities, imm_par (rates
    quiet -> manoeuvring and back, 1/s; the manoeuvring probability at a start) and prob
    (T, E, 2) the model probabilities; c_xm (T, 2, nx), c_pm (T, 2, nx, nx), c_mu (T, 2)
    the carried per-model estimates."""
    dims = anchors.shape[1]
    m = ipar[I_ORDER]
    nx = m * dims
    n_k, n_m = anchors.shape[0], pa.shape[2]
    fa, qa = np.zeros((m, m)), np.zeros((dims, m, m))
    f, tmp, pht = np.zeros((nx, nx)), np.zeros((nx, nx)), np.zeros(nx)
    heard = np.empty(n_k, np.bool_)
    xm, pm = np.zeros((2, nx)), np.zeros((2, nx, nx))
    x0, p0 = np.zeros((2, nx)), np.zeros((2, nx, nx))
    xp, pp = np.zeros((2, nx)), np.zeros((2, nx, nx))
    mu, c, w, ll = np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)
    pi = np.zeros((2, 2))
    b_pa, b_pb = np.zeros((2, n_m), np.int64), np.zeros((2, n_m), np.int64)
    b_in, b_sig, b_rej = np.zeros((2, n_m)), np.zeros((2, n_m)), np.zeros((2, n_m), np.bool_)
    flags = np.zeros((2, 2), np.bool_)
    rate = imm_par[0] + imm_par[1]
    for i in range(t_s.shape[0]):
        x, p = c_x[i].copy(), c_p[i].copy()
        xm[:] = c_xm[i]
        pm[:] = c_pm[i]
        mu[:] = c_mu[i]
        live, gated_run, apart_run = _resume_int(c_int[i])
        t_last = c_flt[i, C_T_LAST]
        n_snap = 0
        while n_snap < snap_t.shape[1] and np.isfinite(snap_t[i, n_snap]):
            n_snap += 1
        for k in range(t_s.shape[1]):
            t = t_s[i, k]
            if not np.isfinite(t):
                continue
            if _needs_start(x, p, live, gated_run, apart_run, low, high, dims, fpar, ipar):
                if not _start(x, p, t, live, i, k, snap_t, snap_xyz, snap_var, n_snap, dims, m,
                              fpar, segment, lost):
                    continue
                live, t_last, gated_run, apart_run = True, t, 0, 0
                for j in range(2):
                    xm[j] = x
                    pm[j] = p
                mu[0], mu[1] = 1.0 - imm_par[2], imm_par[2]
            dt = t - t_last
            moved = -math.expm1(-rate * dt)
            pi[0, 1] = imm_par[0] / rate * moved
            pi[1, 0] = imm_par[1] / rate * moved
            pi[0, 0] = 1.0 - pi[0, 1]
            pi[1, 1] = 1.0 - pi[1, 0]
            for j in range(2):  # mixing
                c[j] = max(pi[0, j] * mu[0] + pi[1, j] * mu[1], imm.MU_FLOOR)
                for q in range(2):
                    w[q] = pi[q, j] * mu[q] / c[j]
                _moments(w, xm, pm, x0[j], p0[j])
            for c_k in range(n_k):
                heard[c_k] = np.isfinite(toa[i, k, c_k])
            for j in range(2):
                xj, pj = x0[j].copy(), p0[j].copy()
                _predict(xj, pj, dt, dims, m, psd[j], damping, fpar, fa, qa, f, tmp)
                xp[j] = xj
                pp[j] = pj
                b_pa[j] = -1
                b_pb[j] = -1
                b_in[j] = np.nan
                b_sig[j] = np.nan
                b_rej[j] = False
                used, gated, ll[j], _, _ = _frame_update(
                    xj, pj, anchors, toa[i, k], var[i, k], heard, dims, fpar, ipar, pht,
                    b_pa[j], b_pb[j], b_in[j], b_sig[j], b_rej[j])
                flags[j, 0], flags[j, 1] = used, gated
                xm[j] = xj
                pm[j] = pj
            top = max(ll[0], ll[1])
            for j in range(2):
                mu[j] = max(c[j] * math.exp(ll[j] - top), imm.MU_FLOOR)
            total = mu[0] + mu[1]
            mu[0], mu[1] = mu[0] / total, mu[1] / total
            _moments(mu, xm, pm, x, p)
            _moments(c, xp, pp, out_xp[i, k], out_pp[i, k])
            out_dt[i, k] = dt
            h = 1 if c[1] > c[0] else 0
            pa[i, k], pb[i, k], innov[i, k] = b_pa[h], b_pb[h], b_in[h]
            sig[i, k], rej[i, k] = b_sig[h], b_rej[h]
            if flags[h, 0]:
                gated_run = 0
            elif flags[h, 1]:
                gated_run += 1
            apart_run = _apart(x, p, at_xyz[i, k], at_var[i, k], apart_run, dims, fpar)
            t_last = t
            out_x[i, k] = x
            out_p[i, k] = p
            prob[i, k] = mu
            live_all[i, k] = True
        _suspend(c_x[i], c_p[i], c_flt[i], c_int[i], x, p, live, gated_run, apart_run,
                 t_last, 0.0, 0.0, 1.0)
        c_xm[i] = xm
        c_pm[i] = pm
        c_mu[i] = mu

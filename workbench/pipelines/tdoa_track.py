"""The track stage of the TDoA methods: snapshot fixes -> EKF over single measurements [-> RTS].

``tdoa-track`` / ``tdoa-smooth`` (radio events): the raw pipeline up to its per-frame
fixes (epochs, clock model, TDoA batch, least squares); each frame's mapped arrivals and
their variances (clock model + timestamp noise) become one epoch of the EKF
(workbench/tracks/tdoa_ekf.py), which whitens the frame's reference pairs; the snapshot
fixes start and reacquire the track. ``tdoa-meas-track`` / ``tdoa-meas-smooth`` (the
tdoa table, workbench/pipelines/meas_stream.py): each logged sample is one epoch; the
windowed ``tdoa-meas`` fixes start the track. ``[track] mode = "smooth"`` smooths the whole
track afterwards: by default the same EKF also runs backward in time and the two are fused
per epoch (workbench/tracks/two_filter.py); ``[track] smoother = "rts"`` runs RTS over the
forward track instead.

Output: one row per frame (per sample), or per tag at ``[track] rate_hz`` from its first to
its last tracked epoch, with the state's position covariance and its velocity. The
measurement details hold, per epoch per pair, the innovation against the prediction
(``residual_m``), its predicted sigma and whether the gates rejected it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockEstimate
from workbench.epochs.assembly import assemble_epochs
from workbench.epochs.tdoa import Epochs, FrameTable
from workbench.measurements.tdoa import TdoaBatch, anchor_variances_m2
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import (
    PipelineOutput,
    StageTimer,
    concat_outputs,
    measurement_frame,
    snapshot_fixes,
)
from workbench.pipelines.solve import Progress
from workbench.pipelines.tdoa_raw import arrivals_m, solve_epochs
from workbench.pipelines.track_params import Smoother, TrackMode, TrackParams
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus
from workbench.tracks.rts import rts_smooth, smooth_at
from workbench.tracks.tdoa_ekf import (
    FrameEpochs,
    PairEpochs,
    Snapshots,
    TrackConfig,
    TrackResult,
    run_track,
)
from workbench.tracks.two_filter import (
    Backward,
    backward_in_forward_order,
    reversed_epochs,
    reversed_snapshots,
    two_filter,
)

log = logging.getLogger(__name__)

#: A track farther than this outside the infrastructure's bounding box is lost, metres.
LOST_MARGIN_M = 2.0


@dataclass(frozen=True)
class Lockstep:
    """Rows of a time-ordered table laid out per tag: idx (T, E) row numbers, -1 padding."""

    tags: np.ndarray
    idx: np.ndarray

    @property
    def present(self) -> np.ndarray:
        """Return (T, E) True where an epoch exists."""
        return self.idx >= 0

    def take(self, values: np.ndarray, fill: float | int) -> np.ndarray:
        """Return values[idx] (T, E, ...) with ``fill`` on padding."""
        out = np.asarray(values)[np.maximum(self.idx, 0)]
        pad = ~self.present
        if out.ndim > 2:
            pad = pad.reshape(pad.shape + (1,) * (out.ndim - 2))
        return np.where(pad, fill, out)


def lockstep(tag: np.ndarray, t_ns: np.ndarray) -> Lockstep:
    """Return the per-tag layout of rows with tags ``tag`` (n,) and times ``t_ns`` (n,)."""
    tags, codes = np.unique(np.asarray(tag).astype(str), return_inverse=True)
    order_ = np.lexsort((np.asarray(t_ns), codes))
    counts = np.bincount(codes, minlength=len(tags))
    starts = np.cumsum(counts) - counts
    sorted_codes = codes[order_]
    pos = np.arange(len(order_)) - starts[sorted_codes]
    idx = np.full((len(tags), int(counts.max(initial=0))), -1, dtype=np.int64)
    idx[sorted_codes, pos] = order_
    return Lockstep(tags, idx)


def snapshot_rows(fixes: FixBatch, dims: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (ok (n,), xyz (n, dims) m, per-axis variance (n,) m^2) of snapshot fixes: what
    a track starts and reacquires from."""
    ok = fixes.ok & np.isfinite(fixes.xyz_m[:, :dims]).all(1)
    cov = np.nan_to_num(fixes.cov_m2[:, :dims, :dims])
    return ok, fixes.xyz_m[:, :dims], np.trace(cov, axis1=1, axis2=2) / dims


def snapshots_of(layout: Lockstep, t_s: np.ndarray, tag: np.ndarray, ok: np.ndarray,
                 xyz_m: np.ndarray, var_m2: np.ndarray) -> Snapshots:
    """Return the ok snapshot fixes per tag of ``layout`` from :func:`snapshot_rows`'
    columns, the fixes at times ``t_s`` (n,) of tags ``tag`` (n,)."""
    dims = xyz_m.shape[1]
    rows = [np.flatnonzero(ok & (np.asarray(tag).astype(str) == name)) for name in layout.tags]
    width = max((len(r) for r in rows), default=0)
    ts, xyz = np.full((len(rows), width), np.nan), np.full((len(rows), width, dims), np.nan)
    vs = np.full((len(rows), width), np.nan)
    for i, r in enumerate(rows):
        r = r[np.argsort(t_s[r], kind="stable")]
        ts[i, : len(r)], xyz[i, : len(r)], vs[i, : len(r)] = t_s[r], xyz_m[r], var_m2[r]
    return Snapshots(ts, xyz, vs)


def snapshots(layout: Lockstep, t_s: np.ndarray, fixes: FixBatch, tag: np.ndarray, dims: int
              ) -> Snapshots:
    """Return the ok snapshot fixes per tag of ``layout``, with their per-axis variance."""
    return snapshots_of(layout, t_s, tag, *snapshot_rows(fixes, dims))


def _fq(res: TrackResult, dims: int, cfg: TrackConfig) -> tuple[np.ndarray, np.ndarray]:
    """Return (F, Q) (T, E, nx, nx) of the filter's prediction into each epoch, Q with the
    adaptive scale the filter used (the smoother runs on the filter's Q sequence)."""
    t_count, e_count = res.dt_s.shape
    scale = np.nan_to_num(res.q_scale.ravel(), nan=1.0)
    f, q = cfg.transition(np.minimum(res.dt_s.ravel(), cfg.max_dt_s), dims, scale)
    nx = f.shape[-1]
    return f.reshape(t_count, e_count, nx, nx), q.reshape(t_count, e_count, nx, nx)


def _boundary(res: TrackResult, cfg: TrackConfig) -> np.ndarray:
    """Return (T, E) True where an epoch does not follow its predecessor by the motion model."""
    return res.segment | ~res.live | (res.dt_s > cfg.max_dt_s)


def smoothed(res: TrackResult, dims: int, cfg: TrackConfig) -> tuple[np.ndarray, np.ndarray]:
    """Return (x, p) of the RTS-smoothed track, (T, E, nx) and (T, E, nx, nx)."""
    f, q = _fq(res, dims, cfg)
    return rts_smooth(res.x, res.p, res.x_pred, res.p_pred, f, q, _boundary(res, cfg))


def fused(res: TrackResult, backward: Backward, cfg: TrackConfig
          ) -> tuple[np.ndarray, np.ndarray]:
    """Return (x, p) of the two-filter smoothed track: the forward track ``res`` fused with
    the time-reversed one, (T, E, nx) and (T, E, nx, nx)."""
    return two_filter(res.x, res.p, res.x_pred, res.p_pred, res.live, _boundary(res, cfg),
                      backward)


def newest_s(epochs: PairEpochs | FrameEpochs, snaps: Snapshots) -> float:
    """Return the newest time of the epochs and fixes (0 at least): the two-filter
    smoother's backward run starts there."""
    return float(np.nanmax(np.concatenate([epochs.t_s.ravel(), snaps.t_s.ravel(), [0.0]])))


def backward_track(anchors_m: np.ndarray, epochs: PairEpochs | FrameEpochs, snaps: Snapshots,
                   dims: int, params: TrackParams,
                   bounds_m: tuple[np.ndarray, np.ndarray], t_end_s: float | None = None
                   ) -> Backward | None:
    """Return the time-reversed track of the two-filter smoother (None unless it is asked for).

    ``snaps``: the snapshot fixes, each stamped at the time of its *oldest* measurement (a
    frame's fix at its frame; a window's at its first sample), so that the backward filter
    starts past every measurement of the fix (two_filter.reversed_snapshots). Times are
    reversed about ``t_end_s`` (default: the newest epoch or fix; a part of the tags run
    alone passes the whole run's, so that its reversed times are the same floats).
    """
    if params.mode is not TrackMode.SMOOTH or params.smoother is not Smoother.TWO_FILTER:
        return None
    cfg = params.filter_config()
    t_end = newest_s(epochs, snaps) if t_end_s is None else t_end_s
    res = run_track(anchors_m, reversed_epochs(epochs, t_end), reversed_snapshots(snaps, t_end),
                    dims=dims, cfg=cfg, bounds_m=bounds_m)
    return backward_in_forward_order(res.x, res.p, res.x_pred, res.p_pred, res.live,
                                     _boundary(res, cfg), epochs.t_s, dims)


def rate_grid(t_first_s: float, t_last_s: float, rate_hz: float) -> np.ndarray:
    """Return the output times of a track live from ``t_first_s`` to ``t_last_s``, s."""
    return np.arange(t_first_s, t_last_s + 0.5 / rate_hz, 1.0 / rate_hz)


def grid_at(t_first_s: float, rate_hz: float, i: np.ndarray) -> np.ndarray:
    """Return the points ``i`` of :func:`rate_grid` from ``t_first_s``, bit for bit as
    ``np.arange`` computes them (point 1 is first + step, point i first + i (step'), step'
    = (first + step) - first), without the points before them."""
    step = 1.0 / rate_hz
    out = t_first_s + np.asarray(i, np.int64) * ((t_first_s + step) - t_first_s)
    return np.where(np.asarray(i) == 1, t_first_s + step, out)


def epoch_before(res: TrackResult, t_s: np.ndarray, ti: np.ndarray, tau: np.ndarray
                 ) -> np.ndarray:
    """Return (m,) the newest live epoch of tag ti at or before each tau (the first one
    before it: none comes earlier)."""
    k = np.zeros(len(tau), np.int64)
    for i in np.unique(ti).tolist():
        live = np.flatnonzero(res.live[i])
        mine = ti == i
        k[mine] = live[np.maximum(np.searchsorted(t_s[i, live], tau[mine], side="right") - 1, 0)]
    return k


def _at_rate(res: TrackResult, x: np.ndarray, p: np.ndarray, t_s: np.ndarray, rate_hz: float,
             smooth: bool, dims: int, cfg: TrackConfig
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (tag index (m,), tau (m,) s, x (m, nx), p (m, nx, nx)) on a fixed-rate grid."""
    tags: list[np.ndarray] = []
    taus: list[np.ndarray] = []
    for i in range(len(t_s)):
        live = np.flatnonzero(res.live[i])
        if not live.size:
            continue
        grid = rate_grid(t_s[i, live[0]], t_s[i, live[-1]], rate_hz)
        tags.append(np.full(len(grid), i))
        taus.append(grid)
    ti = np.concatenate(tags) if tags else np.empty(0, np.int64)
    tau = np.concatenate(taus) if taus else np.empty(0)
    xs, ps = rate_states(res, x, p, t_s, ti, tau, smooth, dims, cfg)
    return ti, tau, xs, ps


def rate_states(res: TrackResult, x: np.ndarray, p: np.ndarray, t_s: np.ndarray,
                ti: np.ndarray, tau: np.ndarray, smooth: bool, dims: int, cfg: TrackConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """Return (x (m, nx), p (m, nx, nx)) of tags ``ti`` at times ``tau`` (m,): predicted from
    the epoch before, and smoothed with the one after (``smooth``; x, p the smoothed
    states). The epoch after each tau must be in ``res`` where the track runs on past it."""
    k = epoch_before(res, t_s, ti, tau)
    e_count = res.live.shape[1]
    nxt = np.minimum(k + 1, e_count - 1)
    follows = (k + 1 < e_count) & ~_boundary(res, cfg)[ti, nxt]
    # between two epochs, the level the filter predicted the next one with (set after epoch k)
    scale = np.nan_to_num(np.where(follows, res.q_scale[ti, nxt], res.q_scale[ti, k]), nan=1.0)
    f_to, q_to = cfg.transition(np.minimum(tau - t_s[ti, k], cfg.max_dt_s), dims, scale)
    has_next = smooth & follows
    f_from, q_from = cfg.transition(np.where(has_next, t_s[ti, nxt] - tau, 0.0), dims, scale)
    return smooth_at(res.x[ti, k] if smooth else x[ti, k], res.p[ti, k] if smooth else p[ti, k],
                     res.x_pred[ti, nxt], res.p_pred[ti, nxt], x[ti, nxt], p[ti, nxt],
                     f_to, q_to, f_from, q_from, has_next)


def fix_batch(x: np.ndarray, p: np.ndarray, live: np.ndarray, n_meas: np.ndarray,
               rms: np.ndarray, dims: int) -> tuple[FixBatch, np.ndarray]:
    """Return (FixBatch, velocity (n, 3)) of states x (n, nx), p (n, nx, nx)."""
    n = len(x)
    xyz, cov, vel = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    xyz[live, :dims] = x[live, :dims]
    cov[live, :dims, :dims] = p[live, :dims, :dims]
    vel[live, :dims] = x[live, dims : 2 * dims]
    status = np.where(live, FixStatus.OK.value, FixStatus.TOO_FEW_MEASUREMENTS.value)
    return FixBatch(xyz, cov, rms, n_meas, status.astype(STATUS_DTYPE)), vel


@dataclass(frozen=True)
class _Source:
    """The rows the epochs came from: host time, tag, seq, and names of the anchor columns."""

    t_ns: np.ndarray
    tag: np.ndarray
    seq: np.ndarray
    anchor_names: tuple[str, ...]
    t0_ns: int


def track_output(res: TrackResult, layout: Lockstep, src: _Source, ddiff_m: np.ndarray,
                 params: TrackParams, dims: int, counts: dict[str, int],
                 backward: Backward | None = None) -> PipelineOutput:
    """Return the PipelineOutput of a track: per source row, or at ``params.rate_hz``.

    ``ddiff_m`` (T, E, M): the measured difference of each pair slot (for the details);
    ``backward``: the time-reversed track, for the two-filter smoother.
    """
    cfg = params.filter_config()
    smooth = params.mode is TrackMode.SMOOTH
    x, p = res.x, res.p
    if smooth and backward is not None:
        x, p = fused(res, backward, cfg)
    elif smooth:
        x, p = smoothed(res, dims, cfg)
    n_used, rms = pair_rms(res.pair_a, res.rejected, res.innovation_m)
    t_s = layout.take((src.t_ns - src.t0_ns) * 1e-9, np.nan)
    if params.rate_hz > 0:
        ti, tau, xr, pr = _at_rate(res, x, p, t_s, params.rate_hz, smooth, dims, cfg)
        n = len(tau)
        fixes, vel = fix_batch(xr, pr, np.ones(n, bool), np.zeros(n, np.int64),
                                np.full(n, np.nan), dims)
        t_ns = src.t0_ns + np.round(tau * 1e9).astype(np.int64)
        tag, seq = layout.tags[ti].astype(object), np.full(n, -1, np.int64)
        # each epoch's measurements belong to the first output row at or after it
        row_of = np.full(layout.idx.shape, -1)
        for i in range(len(layout.tags)):
            mine = np.flatnonzero(ti == i)
            if mine.size:
                at = np.searchsorted(tau[mine], t_s[i], side="left")
                row_of[i] = np.where(np.isfinite(t_s[i]), mine[np.minimum(at, mine.size - 1)], -1)
    else:
        n = len(src.t_ns)
        rows = layout.idx[layout.present]
        xs, ps = np.full((n, x.shape[-1]), np.nan), np.full((n,) + p.shape[-2:], np.nan)
        live, n_meas, rms_rows = np.zeros(n, bool), np.zeros(n, np.int64), np.full(n, np.nan)
        xs[rows], ps[rows] = x[layout.present], p[layout.present]
        live[rows], n_meas[rows], rms_rows[rows] = (res.live[layout.present],
                                                    n_used[layout.present], rms[layout.present])
        fixes, vel = fix_batch(xs, ps, live, n_meas, rms_rows, dims)
        t_ns, tag, seq = src.t_ns, src.tag, src.seq
        row_of = layout.idx
    details = pair_details(res.pair_a, res.pair_b, ddiff_m, res.sigma_m, res.rejected,
                           res.innovation_m, row_of, src.anchor_names)
    counts = {**counts, "measurements_rejected": int(res.rejected.sum()),
              "track_lost": int(res.lost.sum())}
    return PipelineOutput(dims, t_ns, tag, seq, fixes, fixes.n_meas.copy(), details,
                          pd.DataFrame(), counts, velocity_mps=vel)


def pair_rms(pair_a: np.ndarray, rejected: np.ndarray, innovation_m: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Return (pairs used, RMS of their innovations (NaN: none)) per epoch of (..., M) pair
    slots; summed slot after slot, so padding slots (a stream's narrower windows) leave the
    sum's bits alone."""
    used = (pair_a >= 0) & ~rejected
    n_used = used.sum(-1)
    sq = np.where(used, innovation_m, 0.0) ** 2
    total = np.cumsum(sq, axis=-1)[..., -1] if sq.shape[-1] else np.zeros(sq.shape[:-1])
    return n_used, np.where(n_used > 0, np.sqrt(total / np.maximum(n_used, 1)), np.nan)


def pair_details(pair_a: np.ndarray, pair_b: np.ndarray, ddiff_m: np.ndarray,
                 sigma_m: np.ndarray, rejected: np.ndarray, innovation_m: np.ndarray,
                 row_of: np.ndarray, names: tuple[str, ...]) -> pd.DataFrame:
    """Return a row per epoch per pair: fix (output row), pair, ddiff, sigma, gated, innovation.

    The pair slots (..., M), each epoch's output row ``row_of`` (...) (-1: none)."""
    keep = (pair_a >= 0) & (row_of[..., None] >= 0)
    fix = np.broadcast_to(row_of[..., None], keep.shape)[keep]
    order_ = np.argsort(fix, kind="stable")

    def col(values: np.ndarray) -> np.ndarray:
        return values[keep][order_][:, None]

    frame = measurement_frame(names, col(pair_a), col(pair_b), col(ddiff_m), col(sigma_m),
                              col(rejected), col(innovation_m))
    return frame.assign(fix=fix[order_])


def _t0(t_ns: np.ndarray) -> int:
    return int(np.min(t_ns)) if len(t_ns) else 0


def frame_ddiff(res: TrackResult, layout: Lockstep, toa: np.ndarray) -> np.ndarray:
    """Return (T, E, M) toa[b] - toa[a] of each pair slot of the track (NaN where none)."""
    t = layout.take(toa, np.nan)
    ti = np.arange(t.shape[0])[:, None, None]
    ei = np.arange(t.shape[1])[None, :, None]
    a, b = np.maximum(res.pair_a, 0), np.maximum(res.pair_b, 0)
    dd = t[ti, ei, b] - t[ti, ei, a]
    return np.where(res.pair_a >= 0, dd, np.nan)


def frame_epochs(frames: FrameTable, est: ClockEstimate, batch: TdoaBatch,
                 config: MethodConfig, t0: int
                 ) -> tuple[Lockstep, np.ndarray, FrameEpochs, np.ndarray]:
    """Return (per-tag layout, t_s (n,) seconds from ``t0`` ns, the frames as track epochs,
    arrival times x c (n, K)) of mapped frames."""
    toa = arrivals_m(est, batch)
    var = anchor_variances_m2(est.var_ticks2, config.clock.rx_var_ticks2,
                              config.measurements.clock_variance)
    layout = lockstep(frames.tag, frames.t_ns)
    t_s = (frames.t_ns - t0) * 1e-9
    epochs = FrameEpochs(layout.take(t_s, np.nan), layout.take(toa, np.nan),
                         layout.take(var, np.nan))
    return layout, t_s, epochs, toa


def _track_epochs(ep: Epochs, survey: Survey, config: MethodConfig, timer: StageTimer,
                  progress: Progress | None, t0: int) -> PipelineOutput:
    """Return the track of the frames of one sync-node time base."""
    snap, est, batch = solve_epochs(ep, survey, config, timer, progress)
    with timer.stage("track"):
        f = ep.frames
        layout, t_s, epochs, toa = frame_epochs(f, est, batch, config, t0)
        snaps = snapshots(layout, t_s, snap.fixes, f.tag, ep.dims)
        res = run_track(ep.anchors_m, epochs, snaps, dims=ep.dims,
                        cfg=config.track.filter_config(),
                        bounds_m=survey.bounds_m(LOST_MARGIN_M))
        back = backward_track(ep.anchors_m, epochs, snaps, ep.dims, config.track,
                              survey.bounds_m(LOST_MARGIN_M))
        src = _Source(f.t_ns, f.tag, f.seq, ep.syncs.anchors, t0)
        out = track_output(res, layout, src, frame_ddiff(res, layout, toa), config.track,
                           ep.dims, snap.counts, back)
    _log_track(out, res)
    return replace(out, clock_traces=snap.clock_traces, snapshots=snapshot_fixes(snap))


def run_radio_track(rx: pd.DataFrame, tx: pd.DataFrame, survey: Survey, config: MethodConfig,
                    tag: str | None = None, progress: Progress | None = None,
                    boot: pd.DataFrame | None = None) -> PipelineOutput:
    """Return the track of every tag over the RANGE frames of the RX/TX tables."""
    timer = StageTimer()
    with timer.stage("epochs"):
        parts, counts = assemble_epochs(rx, tx, survey, config.epochs, tag, boot,
                                        config.gating.nlos_gap_db)
    t0 = min((_t0(p.frames.t_ns) for p in parts if len(p.frames.t_ns)), default=0)
    outs = [_track_epochs(ep, survey, config, timer, progress, t0) for ep in parts]
    out = concat_outputs(outs, survey.dimensions)
    for o in outs:
        for key, value in o.counts.items():
            counts[key] = counts.get(key, 0) + value
    return replace(out, counts=counts, timings_s=timer.seconds)


def _log_track(out: PipelineOutput, res: TrackResult) -> None:
    log.info("track: %d rows, %d ok, %d measurements rejected, lost %d times",
             len(out.t_ns), int(out.fixes.ok.sum()), int(res.rejected.sum()), int(res.lost.sum()))


__all__ = ["Lockstep", "backward_track", "fused", "lockstep",
           "run_radio_track", "smoothed", "snapshot_rows", "snapshots", "snapshots_of",
           "track_output"]

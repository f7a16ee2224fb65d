"""The track stage of ``tdoa-track`` and ``tdoa-smooth`` over a stream's windows.

:class:`TrackStream` takes each window's mapped frames and their snapshot fixes (what
:class:`~workbench.pipelines.incremental.StreamSolver` solved) and runs the causal EKF on
from where the window before left it: per time base and tag the loop's state
(:class:`~workbench.tracks.tdoa_ekf.TrackCarry`: x, P, the adaptive level, the rejected /
disagreeing runs, the last epoch's time) and the newest snapshot fix, which a track that
is lost at the start of a window reacquires from. Each time base's track starts afresh, as
in :func:`~workbench.pipelines.tdoa_track.run_radio_track`. What it holds between windows:

* the filter (per frame): nothing but the carry; each window's rows are final.
* ``[track] rate_hz``: the tag's newest epoch (the output between it and the next one waits
  for the next one; the newest point waits for the next point too, as the epochs after a
  track's last point go with it) and the epochs whose measurement details wait for their
  output row. The grid is the whole-log one: from the tag's first live epoch,
  ``np.arange``'s points.
* the smoother (``tdoa-smooth``): a fixed lag. An epoch is output once the track has run
  ``[track] smooth_lag_s`` past it (the newest epoch of the time base); until then it is
  held, and each window's backward pass runs from the newest epoch over the held ones:
  RTS (``smoother = "rts"``), or the two-filter smoother's backward EKF, started afresh
  from the newest epoch with the held epochs' arrivals and snapshot fixes (which the held
  rows keep for it) and fused with the forward filter's states as the whole log does.

The filter's output is bit for bit the whole-log one (tests/workbench/pipelines/
test_track_stream.py); the smoother's differs by what the lag leaves out: the backward pass
from the end of the log reaches an epoch with what it learnt after the lag, which the
stream's has not seen (docs/methods.md, "Incremental replay").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockEstimate
from workbench.epochs.tdoa import FrameTable
from workbench.measurements.tdoa import TdoaBatch
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import PipelineOutput
from workbench.pipelines.tdoa_track import (
    LOST_MARGIN_M,
    Lockstep,
    backward_track,
    fix_batch,
    frame_ddiff,
    frame_epochs,
    fused,
    grid_at,
    lockstep,
    pair_details,
    pair_rms,
    rate_grid,
    rate_states,
    smoothed,
    snapshot_rows,
    snapshots,
    snapshots_of,
)
from workbench.pipelines.track_params import Smoother, TrackMode
from workbench.solvers.fixes import FixBatch
from workbench.tracks.motion import order
from workbench.tracks.resident import release_compiler_code
from workbench.tracks.tdoa_ekf import (
    FrameEpochs,
    PairEpochs,
    Snapshots,
    TrackCarry,
    TrackResult,
    run_track,
)

#: Per epoch pair slots (n, M) and clock columns (n, K), and what pads those of a narrower
#: window (a time base gains a clock column when an anchor restarts).
_SLOT_FILL = {"pa": -1, "pb": -1, "innov": np.nan, "sig": np.nan, "rej": False,
              "ddiff": np.nan, "toa": np.nan, "var": np.nan}


@dataclass
class TrackRows:
    """Epochs of one time base as flat rows (n, ...) in time order: the filter's result per
    epoch, the final (smoothed) state ``xs``/``ps`` and ``done`` (output already); for the
    two-filter smoother also the epoch's inputs (``toa``, ``var`` (n, K) as in
    :class:`~workbench.tracks.tdoa_ekf.FrameEpochs`) and its snapshot fix (``snap_ok``,
    ``snap_xyz`` (n, dims), ``snap_var``), which the backward filter runs over."""

    cols: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.cols["t_s"])

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self.__dict__["cols"][name]
        except KeyError:
            raise AttributeError(name) from None

    def take(self, idx: np.ndarray) -> TrackRows:
        return TrackRows({k: v[idx] for k, v in self.cols.items()})

    @staticmethod
    def concat(a: TrackRows | None, b: TrackRows) -> TrackRows:
        """Return a's rows then b's, the pair slots and clock columns padded to the wider."""
        if a is None or not len(a):
            return b
        out = {}
        for k in b.cols:
            va, vb = a.cols[k], b.cols[k]
            if k in _SLOT_FILL:
                m = max(va.shape[1], vb.shape[1])
                va, vb = (_pad(v, m, _SLOT_FILL[k]) for v in (va, vb))
            out[k] = np.concatenate([va, vb])
        return TrackRows(out)


def _pad(v: np.ndarray, m: int, fill: float | int | bool) -> np.ndarray:
    if v.shape[1] == m:
        return v
    return np.concatenate([v, np.full((len(v), m - v.shape[1]), fill, v.dtype)], axis=1)


def _result(rows: TrackRows) -> tuple[Lockstep, TrackResult, np.ndarray]:
    """Return (the rows' per-tag layout, the rows as a lockstep TrackResult with the
    whole-log padding, t_s (T, E))."""
    layout = lockstep(rows.tag, rows.t_ns)

    def tk(name: str, fill: float | int | bool) -> np.ndarray:
        return layout.take(rows.cols[name], fill)

    t_count = len(layout.tags)
    res = TrackResult(tk("x", np.nan), tk("p", np.nan), tk("x_pred", np.nan),
                      tk("p_pred", np.nan), tk("dt", 0.0), tk("seg", False), tk("live", False),
                      tk("pa", -1), tk("pb", -1), tk("innov", np.nan), tk("sig", np.nan),
                      tk("rej", False), np.zeros(t_count, np.int64),
                      np.zeros(layout.idx.shape + (0,)), tk("q", np.nan))
    return layout, res, tk("t_s", np.nan)


def _count_below(t_first_s: float, rate_hz: float, upper_s: float) -> int:
    """Return how many points of the grid from ``t_first_s`` are before ``upper_s``."""
    n = max(int(math.ceil((upper_s - t_first_s) * rate_hz)), 0)
    while n > 0 and grid_at(t_first_s, rate_hz, np.array([n - 1]))[0] >= upper_s:
        n -= 1
    while grid_at(t_first_s, rate_hz, np.array([n]))[0] < upper_s:
        n += 1
    return n


class TimeBaseTrack:
    """The track of every tag of one sync-node time base, window by window (the frames of
    :meth:`step`; the logged samples of meas_stream's subclass)."""

    def __init__(self, survey: Survey, config: MethodConfig, t0_ns: int) -> None:
        self.config, self.params = config, config.track
        self.cfg = config.track.filter_config()
        self.dims = survey.dimensions
        self.bounds = survey.bounds_m(LOST_MARGIN_M)
        self.t0_ns = t0_ns
        self.smooth = self.params.mode is TrackMode.SMOOTH
        self.two_filter = self.smooth and self.params.smoother is Smoother.TWO_FILTER
        self.anchors_m = np.empty((0, 3))  # the newest window's: every clock column so far
        self.rate_hz = self.params.rate_hz
        self.carry = TrackCarry.start(0, order(self.cfg.model) * self.dims, self.cfg)
        self.tag_row: dict[str, int] = {}
        self.last_snap: dict[str, tuple[float, np.ndarray, float]] = {}
        self.held: TrackRows | None = None
        self.details: TrackRows | None = None  # at a rate: epochs not yet given an output row
        self.grid: dict[str, list[float]] = {}  # at a rate: [first live epoch, points out]
        self.newest_s = -np.inf
        self.names: tuple[str, ...] = ()
        self.rejected = self.lost = 0

    def step(self, frames: FrameTable, fixes: FixBatch, est: ClockEstimate, batch: TdoaBatch,
             anchors_m: np.ndarray, names: tuple[str, ...]) -> PipelineOutput | None:
        """Return the output the frames (time order, after the ones before) make final."""
        self.names, self.anchors_m = names, anchors_m
        return self._take(self._filter(frames, fixes, est, batch, anchors_m))

    def _take(self, new: TrackRows, closing: bool = False) -> PipelineOutput | None:
        """Return the output the newly filtered epochs ``new`` make final (``closing``: the
        last of the time base's, so all of it)."""
        self.newest_s = max(self.newest_s, float(new.t_s.max()))
        rows = TrackRows.concat(self.held, new)
        self.held = None  # in rows now
        if self.rate_hz > 0:
            self.details = TrackRows.concat(self.details, new)
        del new  # in rows (a copy where rows were held): not kept beside it
        return self._emit(rows, closing=closing)

    def close(self) -> PipelineOutput | None:
        """Return what is still held (the time base has ended)."""
        if self.held is None or not len(self.held):
            return None
        return self._emit(self.held, closing=True)

    def _filter(self, frames: FrameTable, fixes: FixBatch, est: ClockEstimate,
                batch: TdoaBatch, anchors_m: np.ndarray) -> TrackRows:
        layout, t_s, epochs, toa = frame_epochs(frames, est, batch, self.config, self.t0_ns)
        snaps = self._snapshots(layout.tags, snapshots(layout, t_s, fixes, frames.tag,
                                                       self.dims))
        res, cols, flat = self._run(layout, t_s, epochs, snaps, anchors_m, frames.t_ns,
                                    frames.tag, frames.seq)
        cols["ddiff"] = flat(frame_ddiff(res, layout, toa))
        if self.two_filter:
            ok, xyz, var = snapshot_rows(fixes, self.dims)
            cols.update(toa=flat(epochs.toa_m), var=flat(epochs.var_m2), snap_ok=ok,
                        snap_xyz=xyz, snap_var=var)
        return TrackRows(cols)

    def _run(self, layout: Lockstep, t_s: np.ndarray, epochs: FrameEpochs | PairEpochs,
             snaps: Snapshots, anchors_m: np.ndarray, t_ns: np.ndarray, tag: np.ndarray,
             seq: np.ndarray) -> tuple[TrackResult, dict[str, np.ndarray],
                                       Callable[[np.ndarray], np.ndarray]]:
        """Return (the track run on from the carry over ``epochs``, the rows' columns but
        the measured differences, the (T, E, ...) -> (n, ...) flattening of the result)."""
        idx = self._carry_rows(layout.tags)
        carry = self.carry.rows(idx)
        res = run_track(anchors_m, epochs, snaps, dims=self.dims, cfg=self.cfg,
                        bounds_m=self.bounds, carry=carry)
        release_compiler_code()  # the loops are loaded: LLVM's code is idle (resident.py)
        self.carry.put(idx, carry)
        self.rejected += int(res.rejected.sum())
        self.lost += int(res.lost.sum())
        present = layout.present
        at = layout.idx[present]

        def flat(values: np.ndarray) -> np.ndarray:
            out = np.empty((len(t_s),) + values.shape[2:], values.dtype)
            out[at] = values[present]
            return out

        cols = {"t_ns": t_ns, "tag": np.asarray(tag, dtype=object), "seq": seq, "t_s": t_s,
                "x": flat(res.x), "p": flat(res.p), "x_pred": flat(res.x_pred),
                "p_pred": flat(res.p_pred), "dt": flat(res.dt_s), "seg": flat(res.segment),
                "live": flat(res.live), "q": flat(res.q_scale), "pa": flat(res.pair_a),
                "pb": flat(res.pair_b), "innov": flat(res.innovation_m),
                "sig": flat(res.sigma_m), "rej": flat(res.rejected)}
        # the final states: the filter's, which only the smoother writes over
        xs, ps = (cols["x"].copy(), cols["p"].copy()) if self.smooth else (cols["x"], cols["p"])
        cols.update(xs=xs, ps=ps, done=np.zeros(len(t_s), bool))
        return res, cols, flat

    def _carry_rows(self, tags: np.ndarray) -> np.ndarray:
        idx = np.array([self.tag_row.setdefault(str(t), len(self.tag_row)) for t in tags],
                       dtype=np.int64)
        if len(self.tag_row) > len(self.carry.x):
            self.carry = self.carry.grow(len(self.tag_row), self.cfg)
        return idx

    def _snapshots(self, tags: np.ndarray, snaps: Snapshots) -> Snapshots:
        """Return the window's snapshot fixes behind each tag's newest one before it (a track
        reacquires from a fix up to ``reacquire_age_s`` old); remember the newest."""
        t_count, width = snaps.t_s.shape
        ts, var = np.full((t_count, width + 1), np.nan), np.full((t_count, width + 1), np.nan)
        xyz = np.full((t_count, width + 1, self.dims), np.nan)
        for i, name in enumerate(str(t) for t in tags):
            n = int(np.isfinite(snaps.t_s[i]).sum())
            prev = self.last_snap.get(name)
            off = 0 if prev is None else 1
            if prev is not None:
                ts[i, 0], xyz[i, 0], var[i, 0] = prev
            ts[i, off:off + n], xyz[i, off:off + n] = snaps.t_s[i, :n], snaps.xyz_m[i, :n]
            var[i, off:off + n] = snaps.var_m2[i, :n]
            if n:
                self.last_snap[name] = (float(snaps.t_s[i, n - 1]),
                                        snaps.xyz_m[i, n - 1].copy(), float(snaps.var_m2[i, n - 1]))
        return Snapshots(ts, xyz, var)

    def _emit(self, rows: TrackRows, closing: bool) -> PipelineOutput | None:
        if self.smooth:
            self._smooth(rows)
        ready = ~rows.done
        if self.smooth and not closing:
            ready &= rows.t_s <= self.newest_s - self.params.smooth_lag_s
        if self.rate_hz <= 0:
            self.held = rows.take(np.flatnonzero(~ready & ~rows.done))
            return self._per_frame(rows if ready.all() else rows.take(np.flatnonzero(ready)))
        rows.done[ready] = True
        out = self._at_rate(rows, closing)
        self.held = rows.take(np.flatnonzero(self._keep(rows)))
        return out

    def _smooth(self, rows: TrackRows) -> None:
        """Smooth the rows not yet out: RTS backward from the newest epoch, or the fusion
        with the backward filter run from the newest epoch over the rows (two-filter), one
        tag at a time (each tag's run is its own; one tag's (E, ...) arrays at a time)."""
        if not self.two_filter:
            self._smooth_part(rows, np.arange(len(rows)), None)
            return
        # the start of one run over every tag (tdoa_track.newest_s: the snapshot fixes are
        # at their rows' times)
        t_end = max(float(np.nanmax(rows.t_s)), 0.0)
        tags = rows.tag.astype(str)
        for name in np.unique(tags).tolist():
            self._smooth_part(rows, np.flatnonzero(tags == name), t_end)

    def _smooth_part(self, rows: TrackRows, idx: np.ndarray, t_end: float | None) -> None:
        """Smooth rows ``idx`` (a tag's, or all of them)."""
        part = rows.take(idx) if len(idx) < len(rows) else rows
        layout, res, t_s = _result(part)
        if self.two_filter:
            epochs, snaps = self._backward_inputs(part, layout, t_s)
            back = backward_track(self.anchors_m, epochs, snaps, self.dims, self.params,
                                  self.bounds, t_end)
            release_compiler_code()
            assert back is not None  # the params ask for the two-filter smoother
            x, p = fused(res, back, self.cfg)
        else:
            x, p = smoothed(res, self.dims, self.cfg)
        present = layout.present
        todo = ~part.done[layout.idx[present]]
        at = idx[layout.idx[present][todo]]
        rows.xs[at], rows.ps[at] = x[present][todo], p[present][todo]

    def _backward_inputs(self, part: TrackRows, layout: Lockstep, t_s: np.ndarray
                         ) -> tuple[FrameEpochs | PairEpochs, Snapshots]:
        """Return the epochs and snapshot fixes of the rows ``part`` (laid out per tag as
        ``layout``, times ``t_s`` (T, E)) that the two-filter smoother's backward pass runs
        over: the frames' arrivals and their own fixes."""
        epochs = FrameEpochs(t_s, layout.take(part.toa, np.nan), layout.take(part.var, np.nan))
        return epochs, snapshots_of(layout, part.t_s, part.tag, part.snap_ok, part.snap_xyz,
                                    part.snap_var)

    def _keep(self, rows: TrackRows) -> np.ndarray:
        """Return (n,) the rows a rate output still needs: those not out, and per tag the
        epochs out from the one before its next grid point on (the output interpolates
        from them)."""
        keep = ~rows.done
        out_live = rows.done & rows.live
        tags = rows.tag.astype(str)
        for name, (first, n_out) in self.grid.items():
            mine = np.flatnonzero(out_live & (tags == name))
            if not mine.size:
                continue
            tau = grid_at(first, self.rate_hz, np.array([int(n_out)]))[0]
            before = np.flatnonzero(rows.t_s[mine] <= tau)
            keep[mine[before[-1] if before.size else 0:]] = True
        return keep

    def _per_frame(self, rows: TrackRows) -> PipelineOutput | None:
        if not len(rows):
            return None
        n_used, rms = pair_rms(rows.pa, rows.rej, rows.innov)
        fixes, vel = fix_batch(rows.xs, rows.ps, rows.live, n_used, rms, self.dims)
        details = pair_details(rows.pa, rows.pb, rows.ddiff, rows.sig, rows.rej, rows.innov,
                               np.arange(len(rows)), self.names)
        return PipelineOutput(self.dims, rows.t_ns, rows.tag, rows.seq, fixes,
                              fixes.n_meas.copy(), details, pd.DataFrame(), {},
                              velocity_mps=vel)

    def _at_rate(self, rows: TrackRows, closing: bool) -> PipelineOutput | None:
        """Return the grid points whose epochs before and after are out."""
        layout, res, t_s = _result(rows)
        tags = layout.tags
        done = layout.take(rows.done, False) & res.live
        tis, taus = [], []
        for i, name in enumerate(str(t) for t in tags):
            t_done = t_s[i][done[i]]
            if not t_done.size:
                continue
            g = self.grid.setdefault(name, [float(t_done[0]), 0])
            first, n_out = g[0], int(g[1])
            # the newest point waits for the next one: it is the tag's last one when the track
            # ends before another, and the epochs after the last point go with it
            n_hi = (len(rate_grid(first, t_done[-1], self.rate_hz)) if closing
                    else _count_below(first, self.rate_hz, float(t_done[-1])) - 1)
            if n_hi <= n_out:
                continue
            g[1] = n_hi
            tis.append(np.full(n_hi - n_out, i))
            taus.append(grid_at(first, self.rate_hz, np.arange(n_out, n_hi)))
        ti = np.concatenate(tis) if tis else np.empty(0, np.int64)
        tau = np.concatenate(taus) if taus else np.empty(0)
        sel, fix_row = self._detail_rows(tags[ti], tau, closing)
        d = self.details
        if d is None:  # nothing filtered yet
            return None
        w = d.take(sel)
        details = pair_details(w.pa, w.pb, w.ddiff, w.sig, w.rej, w.innov, fix_row, self.names)
        self.details = d.take(np.setdiff1d(np.arange(len(d)), sel))
        if not len(tau):
            return None
        x, p = layout.take(rows.xs, np.nan), layout.take(rows.ps, np.nan)
        xr, pr = rate_states(res, x, p, t_s, ti, tau, self.smooth, self.dims, self.cfg)
        n = len(tau)
        fixes, vel = fix_batch(xr, pr, np.ones(n, bool), np.zeros(n, np.int64),
                               np.full(n, np.nan), self.dims)
        t_ns = self.t0_ns + np.round(tau * 1e9).astype(np.int64)
        return PipelineOutput(self.dims, t_ns, tags[ti].astype(object), np.full(n, -1, np.int64),
                              fixes, fixes.n_meas.copy(), details, pd.DataFrame(), {},
                              velocity_mps=vel)

    def _detail_rows(self, tag: np.ndarray, tau: np.ndarray, closing: bool
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Return (the waiting epochs given an output row now, that row (index into tau)):
        each epoch's measurements go to the first output row at or after it (the tag's last
        row when none is; none when the tag has no output)."""
        d = self.details
        if d is None or not len(d):
            return np.empty(0, np.int64), np.empty(0, np.int64)
        sel, rows = [], []
        names = d.tag.astype(str)
        for name in np.unique(names).tolist():
            mine = np.flatnonzero(tag.astype(str) == name)
            ep = np.flatnonzero(names == name)
            if not mine.size:
                if closing:
                    sel.append(ep)  # no output row ever: the details go with nothing
                    rows.append(np.full(len(ep), -1))
                continue
            at = np.searchsorted(tau[mine], d.t_s[ep], side="left")
            now = (at < mine.size) | closing
            sel.append(ep[now])
            rows.append(mine[np.minimum(at[now], mine.size - 1)])
        if not sel:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        s, r = np.concatenate(sel), np.concatenate(rows)
        order_ = np.argsort(s, kind="stable")
        return s[order_], r[order_]


class TrackStream:
    """The track stage over windows: :meth:`take` each window's mapped frames of a time base
    with their snapshot fixes, :meth:`close` when the stream ends. :attr:`counts`: the
    whole-log track's counts (rejected measurements, losses)."""

    def __init__(self, survey: Survey, config: MethodConfig) -> None:
        self.survey, self.config = survey, config
        self.t0_ns: int | None = None
        self.runs: dict[int, TimeBaseTrack] = {}
        self._closed = {"measurements_rejected": 0, "track_lost": 0}

    @property
    def counts(self) -> dict[str, int]:
        """Return the counts so far: measurements rejected, tracks lost."""
        runs = list(self.runs.values())
        return {"measurements_rejected": self._closed["measurements_rejected"]
                + sum(r.rejected for r in runs),
                "track_lost": self._closed["track_lost"] + sum(r.lost for r in runs)}

    def take(self, segment: int, frames: FrameTable, fixes: FixBatch, est: ClockEstimate,
             batch: TdoaBatch, anchors_m: np.ndarray, names: tuple[str, ...]
             ) -> list[PipelineOutput]:
        """Return the track output made final by time base ``segment``'s next frames (its
        earlier time bases end: frames come in time order, so they get no more; a later
        time base's SYNCs may come before an earlier one's last frames)."""
        if not len(frames.t_ns):
            return []
        outs = self.close(before=segment)
        if self.t0_ns is None:  # frames come in time order: the whole log's first frame
            self.t0_ns = int(frames.t_ns[0])
        run = self.runs.get(segment)
        if run is None:
            run = self.runs[segment] = TimeBaseTrack(self.survey, self.config, self.t0_ns)
        out = run.step(frames, fixes, est, batch, anchors_m, names)
        return outs + ([out] if out is not None else [])

    def close(self, before: int | None = None) -> list[PipelineOutput]:
        """Return what the time bases before ``before`` (all: None) still hold; they end."""
        outs = []
        for segment in sorted(self.runs):
            if before is not None and segment >= before:
                continue
            run = self.runs.pop(segment)
            out = run.close()
            if out is not None:
                outs.append(out)
            self._closed["measurements_rejected"] += run.rejected
            self._closed["track_lost"] += run.lost
        return outs


def tracked(config: MethodConfig) -> bool:
    """Return True where the method has a track stage (tdoa-track, tdoa-smooth, variants)."""
    return config.track.mode is not TrackMode.OFF


__all__ = ["TimeBaseTrack", "TrackRows", "TrackStream", "tracked"]

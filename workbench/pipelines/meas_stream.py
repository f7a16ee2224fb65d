"""The measurement-layer TDoA methods over a stream's windows of the logged tdoa table.

:class:`MeasStream` takes each window of the tdoa table (:meth:`MeasStream.feed`, then
:meth:`MeasStream.flush` at the log's end) and returns what the window makes final:

* ``tdoa-meas``: the windowed fixes of :class:`~workbench.pipelines.tdoa_meas.WindowFixes`,
  which carries each tag's window grid and the samples of its windows still open. The
  fixes are the whole-log ones bit for bit (run_measurements is the same stream fed once).
* ``tdoa-meas-track``: the causal EKF over single samples, carried across windows
  (:class:`~workbench.tracks.tdoa_ekf.TrackCarry` per tag, as the radio track stream of
  :mod:`workbench.pipelines.track_stream` does). A sample goes to the track once every
  windowed fix made at or before its time is known (the track starts and reacquires from
  them): ``window_ms`` behind the stream. The rows are the whole-log ones bit for bit.
* ``tdoa-meas-smooth``: that track smoothed as a fixed-lag pass (``[track] smooth_lag_s``,
  5 s): a sample is output once the track has run that far past it, the two-filter
  smoother's backward pass run from the newest sample over the held ones with the windowed
  fixes stamped at their oldest sample, as the whole-log smoother does over the whole log.

:func:`run_meas_track` (the whole-log replay of the two track methods) is the stream fed the
whole table as its one and last window.

Memory: per tag the samples of the open windows, the snapshot fixes not yet passed by
the track (and, smoothing, those of the lag), and the held rows of the lag.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd

from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import (
    PipelineOutput,
    StageTimer,
    concat_outputs,
    snapshot_fixes,
)
from workbench.pipelines.solve import Progress
from workbench.pipelines.tdoa_meas import (
    NO_SURVEYED,
    NO_TDOA,
    WindowFixes,
    known_samples,
    missing_tag,
)
from workbench.pipelines.tdoa_track import Lockstep, lockstep, snapshot_rows, snapshots_of
from workbench.pipelines.track_params import TrackMode, TrackParams
from workbench.pipelines.track_stream import TimeBaseTrack, TrackRows
from workbench.solvers.tdoa import gate_physical
from workbench.tracks.tdoa_ekf import PairEpochs, Snapshots

#: A sample goes to the track this long before the newest windowed fix known, ns: the
#: track matches a snapshot fix to the sample of its time within 1 us (tdoa_ekf).
_MATCH_NS = 2_000
#: Snapshot fixes stamped at their oldest sample are kept this much longer than the
#: smoother's lag, ns (a window reaches back its length behind its newest sample).
_SNAP_MARGIN_NS = 1_000_000_000


class _Snaps:
    """Snapshot fixes (the ok windowed fixes) as flat columns in the order they came: t_ns
    (at the newest sample), first_ns (at the oldest), tag, xyz (n, dims), var."""

    def __init__(self, dims: int) -> None:
        self.cols: dict[str, np.ndarray] = {
            "t_ns": np.empty(0, np.int64), "first_ns": np.empty(0, np.int64),
            "tag": np.empty(0, object), "xyz": np.empty((0, dims)), "var": np.empty(0)}

    def add(self, out: PipelineOutput, first_ns: np.ndarray) -> None:
        ok, xyz, var = snapshot_rows(out.fixes, out.dims)
        new = {"t_ns": out.t_ns[ok], "first_ns": first_ns[ok],
               "tag": np.asarray(out.tag, dtype=object)[ok], "xyz": xyz[ok], "var": var[ok]}
        self.cols = {k: np.concatenate([v, new[k]]) for k, v in self.cols.items()}

    def of(self, layout: Lockstep, stamp: str, t0_ns: int) -> Snapshots:
        """Return the fixes of the tags of ``layout`` stamped at ``stamp`` (t_ns, first_ns)."""
        c = self.cols
        tag = c["tag"].astype(str)
        ok = np.isin(tag, layout.tags.astype(str))
        return snapshots_of(layout, (c[stamp] - t0_ns) * 1e-9, tag, ok, c["xyz"], c["var"])

    def prune(self, passed_ns: int, keep_from_ns: int | None) -> None:
        """Drop the fixes no sample to come needs: per tag all but the newest before
        ``passed_ns`` (the track's samples are past it), except those stamped at their
        oldest sample at or after ``keep_from_ns`` (the smoother's held rows; None: none)."""
        c = self.cols
        t, tag = c["t_ns"], c["tag"].astype(str)
        keep = t >= passed_ns
        if keep_from_ns is not None:
            keep |= c["first_ns"] >= keep_from_ns
        before = np.flatnonzero(~keep)
        if not before.size:
            return
        for name in np.unique(tag[before]).tolist():
            keep[before[tag[before] == name][-1]] = True  # they came in time order
        self.cols = {k: v[keep] for k, v in c.items()}


class _SampleTrack(TimeBaseTrack):
    """The track of every tag over the logged samples, window by window: the radio track
    stream's state and output (per sample, at a rate, fixed-lag smoothed), with one logged
    sample per epoch."""

    def __init__(self, survey: Survey, config: MethodConfig, t0_ns: int) -> None:
        super().__init__(survey, config, t0_ns)
        self.names = tuple(survey.anchors)
        self.anchors_m = survey.positions(list(self.names))
        self.snaps = _Snaps(self.dims)

    def step_samples(self, s: dict[str, np.ndarray], closing: bool = False
                     ) -> PipelineOutput | None:
        """Return the output the samples ``s`` (columns t_ns, tag, a (-1: gated), b,
        ddiff_m, var_m2, in time order per tag) make final (``closing``: the last ones, so
        everything held too)."""
        layout = lockstep(s["tag"], s["t_ns"])
        t_s = (s["t_ns"] - self.t0_ns) * 1e-9
        epochs = PairEpochs(layout.take(t_s, np.nan), layout.take(s["a"], -1),
                            layout.take(s["b"], -1), layout.take(s["ddiff_m"], np.nan),
                            layout.take(s["var_m2"], np.nan))
        snaps = self.snaps.of(layout, "t_ns", self.t0_ns)
        _, cols, _ = self._run(layout, t_s, epochs, snaps, self.anchors_m, s["t_ns"], s["tag"],
                               np.full(len(t_s), -1, np.int64))
        cols["ddiff"] = s["ddiff_m"][:, None]
        if self.two_filter:  # the samples again, for the backward pass
            cols.update(ea=s["a"], eb=s["b"], ez=s["ddiff_m"], ev=s["var_m2"])
        return self._take(TrackRows(cols), closing)

    def _backward_inputs(self, part: TrackRows, layout: Lockstep, t_s: np.ndarray
                         ) -> tuple[PairEpochs, Snapshots]:
        """Return the held samples and the snapshot fixes stamped at their oldest sample."""
        epochs = PairEpochs(t_s, layout.take(part.ea, -1), layout.take(part.eb, -1),
                            layout.take(part.ez, np.nan), layout.take(part.ev, np.nan))
        return epochs, self.snaps.of(layout, "first_ns", self.t0_ns)

    def held_from_ns(self) -> int | None:
        """Return the oldest time a held row can have, less a margin (None: no smoother)."""
        if not self.smooth:
            return None
        return (self.t0_ns + int((self.newest_s - self.params.smooth_lag_s) * 1e9)
                - _SNAP_MARGIN_NS)


class MeasStream:
    """A measurement-layer method (tdoa-meas, -meas-track, -meas-smooth) over windows of the
    tdoa table: :meth:`feed` each window, :meth:`flush` at the end; :attr:`counts` as the
    whole-log replay's."""

    def __init__(self, survey: Survey, config: MethodConfig, tag: str | None = None,
                 progress: Progress | None = None) -> None:
        self.survey, self.config, self.tag, self.progress = survey, config, tag, progress
        self.tracked = config.track.mode is not TrackMode.OFF
        # a track starts from the windowed fixes of the method without its track stage
        self.windows = WindowFixes(survey, replace(config, track=TrackParams()))
        self.track: _SampleTrack | None = None
        self.pending: dict[str, np.ndarray] | None = None  # samples not yet tracked
        self.rows = 0
        self.tags: set[str] = set()
        self.gated = 0
        #: The snapshot fixes handed to the track, if kept (None: not kept).
        self.snapshots: list[PipelineOutput] | None = None

    @property
    def lag_ns(self) -> int:
        """Return how far behind the windows fed the oldest output still to come can be, ns."""
        lag = self.windows.window_ns + _MATCH_NS
        if self.config.track.mode is TrackMode.SMOOTH:
            lag += int(self.config.track.smooth_lag_s * 1e9)
        return lag

    @property
    def counts(self) -> dict[str, int]:
        """Return the counts so far, as the whole-log replay's."""
        c = self.windows.counts
        if not self.tracked:
            return dict(c)
        track = ({"measurements_rejected": 0, "track_lost": 0} if self.track is None else
                 {"measurements_rejected": self.track.rejected, "track_lost": self.track.lost})
        return {"tdoa_samples": c["tdoa_samples"],
                "tdoa_samples_unsurveyed": c["tdoa_samples_unsurveyed"],
                "samples_gated_physical": self.gated, **track}

    def feed(self, tdoa: pd.DataFrame, end_ns: int | None,
             timer: StageTimer | None = None) -> list[PipelineOutput]:
        """Return the output the tdoa rows of host time before ``end_ns`` make final (None:
        they are the last ones: everything but what :meth:`flush` checks)."""
        timer = timer or StageTimer()
        self.rows += len(tdoa)
        if len(tdoa):
            self.tags.update(tdoa["tag"].astype(str).unique().tolist())
            df, unsurveyed = known_samples(tdoa, self.survey, self.tag)
        else:
            df, unsurveyed = pd.DataFrame(), 0
        return self._step(df, unsurveyed, end_ns, timer)

    def flush(self, timer: StageTimer | None = None) -> list[PipelineOutput]:
        """Return what is still held: the log has ended. MethodError for a log without
        usable tdoa rows (as the whole-log replay)."""
        if not self.rows:
            raise MethodError(NO_TDOA)
        if self.tag is not None and self.tag not in self.tags:
            raise MethodError(missing_tag(self.tag, self.tags))
        if not self.windows.counts["tdoa_samples"]:
            raise MethodError(NO_SURVEYED)
        timer = timer or StageTimer()
        outs = self._step(pd.DataFrame(), 0, None, timer)
        if self.track is not None:
            with timer.stage("track"):
                last = self.track.close()
            outs += [] if last is None else [last]
        return outs

    def _step(self, df: pd.DataFrame, unsurveyed: int, end_ns: int | None,
              timer: StageTimer) -> list[PipelineOutput]:
        got = self.windows.feed(df, unsurveyed, end_ns, timer, self.progress)
        if not self.tracked:
            return [] if got is None else [got[0]]
        with timer.stage("track"):
            self._hold(df)
            if got is not None:
                self._snapshots().add(*got)
                if self.snapshots is not None:
                    self.snapshots.append(snapshot_fixes(got[0]))
            cut = None if end_ns is None else end_ns - self.windows.window_ns - _MATCH_NS
            out = self._track_to(cut)
        return [] if out is None else [out]

    def _snapshots(self) -> _Snaps:
        assert self.track is not None  # a windowed fix has a sample before it
        return self.track.snaps

    def _hold(self, df: pd.DataFrame) -> None:
        """Keep the samples ``df`` for the track, physically gated (a = -1), with the
        track's variances."""
        if not len(df):
            return
        cfg = self.config
        a, b, z = (df[c].to_numpy() for c in ("a", "b", "ddiff_m"))
        gated = np.zeros(len(df), bool)
        if cfg.gating.physical:
            gated = ~gate_physical(self.windows.anchors_m, a[:, None], b[:, None], z[:, None],
                                   cfg.gating.physical_margin_m, dims=self.windows.dims)[:, 0]
        self.gated += int(gated.sum())
        var = df["var_m2"].to_numpy()
        default = cfg.track.sigma_m or cfg.window.sigma_m
        var = np.where(np.isfinite(var) & (var > 0) & (cfg.track.sigma_m == 0), var,
                       default**2)
        new = {"t_ns": df["t_ns"].to_numpy(np.int64), "tag": df["tag"].to_numpy(dtype=object),
               "a": np.where(gated, -1, a), "b": b, "ddiff_m": z, "var_m2": var}
        if self.track is None:  # the first known sample: the whole log's t0
            self.track = _SampleTrack(self.survey, cfg, int(new["t_ns"].min()))
        p = self.pending
        self.pending = new if p is None else {k: np.concatenate([p[k], new[k]]) for k in new}

    def _track_to(self, cut_ns: int | None) -> PipelineOutput | None:
        """Run the track over the held samples before ``cut_ns`` (None: all of them)."""
        p, track = self.pending, self.track
        if p is None or track is None or not len(p["t_ns"]):
            return None
        now = np.ones(len(p["t_ns"]), bool) if cut_ns is None else p["t_ns"] < cut_ns
        if not now.any():
            return None
        rows = np.flatnonzero(now)
        tag_codes = np.unique(p["tag"][rows].astype(str), return_inverse=True)[1]
        rows = rows[np.lexsort((p["t_ns"][rows], tag_codes))]  # as the whole log's samples
        out = track.step_samples({k: v[rows] for k, v in p.items()}, closing=cut_ns is None)
        self.pending = {k: v[~now] for k, v in p.items()}
        passed = int(p["t_ns"][now].max()) + 1 if cut_ns is None else cut_ns
        track.snaps.prune(passed, track.held_from_ns())
        return out


def run_meas_track(tdoa: pd.DataFrame, survey: Survey, config: MethodConfig,
                   tag: str | None = None, progress: Progress | None = None) -> PipelineOutput:
    """Return the track of every tag over the logged TDoA samples ``tdoa`` (one epoch per
    sample; smoothed over the whole log for ``[track] mode = "smooth"``): the stream fed
    the whole table as its one and last window."""
    timer = StageTimer()
    stream = MeasStream(survey, config, tag, progress)
    stream.snapshots = []
    outs = stream.feed(tdoa, None, timer) + stream.flush(timer)
    out = concat_outputs(outs, survey.dimensions)
    return replace(out, counts=stream.counts, timings_s=timer.seconds,
                   snapshots=concat_outputs(stream.snapshots, survey.dimensions))


__all__ = ["MeasStream", "run_meas_track"]

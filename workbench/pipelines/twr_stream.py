"""The TWR methods in host-time windows: each stage fed a window at a time, its state carried.

:class:`TwrStream` takes a window's rx and tx rows (DS-TWR exchanges) or its logged ranges
and returns the fixes of the epochs the window completes. Carried across windows: the
POLL and RESP lines a later FINAL can still match (:class:`ExchangeStream`), each tag's
latest range per anchor (:class:`EpochBuilder`), each tag's history of the two-anchor mode
(the last fix and the last full fix, :func:`solve_carried`), and each tag's EKF
(:class:`TwrEkf`: its state, the time of its last range, its gated and reacquiring runs;
before it starts, how many full epochs were tried to start it). The fixes are those of
the whole-log replay, which is this stream fed one window (:func:`run_twr`).

twr-smooth runs the RTS smoother as a fixed-lag pass: an epoch is handed out once the
window's end is ``[twr] smooth_lag_s`` after it, smoothed over the tag's ranges up to
that end; the rest wait, and :meth:`TwrStream.flush` smooths them over what is left.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.epochs.exchanges import ExchangeStream, exchange_ranges
from workbench.epochs.twr import EpochBuilder, Epochs
from workbench.measurements.calibration import correct_ranges
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import PipelineOutput, StageTimer, concat_fixes
from workbench.pipelines.track_params import TrackMode
from workbench.pipelines.twr_params import RangeSource, TwrParams, TwrSolver, no_ranges_message
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus
from workbench.solvers.twoanchor import History, HistoryConfig, solve_carried
from workbench.solvers.twr import Bounds, Solver, range_residuals_m, solve, solve_batched
from workbench.tracks.twr_ekf import EkfConfig, EkfSteps, EkfTrack, TwrEkf, smoothed_many

_log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]

#: The EKF starts from the first of a tag's first this many full epochs that solves.
_START_TRIES = 20
_FIELDS = ("xyz_m", "cov_m2", "residual_rms_m", "n_meas", "status")


def twr_anchors(survey: Survey, params: TwrParams) -> tuple[str, ...]:
    """Return the anchors a TWR method uses; MethodError when too few or not surveyed."""
    chosen = params.anchors or tuple(survey.anchors)
    missing = [a for a in chosen if a not in survey.anchors]
    if missing:
        raise MethodError(f"twr.anchors {', '.join(missing)} are not anchors of the survey")
    if len(chosen) < survey.dimensions:
        raise MethodError(
            f"{len(chosen)} anchor(s) cannot fix a tag in {survey.dimensions}-D: two-anchor mode "
            f"needs {survey.dimensions}, an unambiguous fix {survey.dimensions + 1}"
        )
    return tuple(chosen)


def _bounds(survey: Survey, params: TwrParams) -> Bounds | None:
    if params.bounds == "none":
        return None
    if params.bounds == "box":
        return np.array(params.box_m[:3]), np.array(params.box_m[3:])
    return survey.bounds_m(params.margin_m)


def _empty(n: int) -> FixBatch:
    return FixBatch(np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan), np.full(n, np.nan),
                    np.zeros(n, dtype=np.int64),
                    np.full(n, FixStatus.TOO_FEW_MEASUREMENTS.value, dtype=STATUS_DTYPE))


def _rows(fb: FixBatch, sel: slice | np.ndarray) -> FixBatch:
    return FixBatch(*(getattr(fb, f)[sel] for f in _FIELDS))


@dataclass(frozen=True, slots=True)
class _Site:
    """What every tag's solver shares: anchor positions (K, 3), dims, box, parameters."""

    anchors_m: np.ndarray
    dims: int
    bounds: Bounds | None
    params: TwrParams


class _TagFixes:
    """One tag's snapshot fixes (closed form, Powell, BFGS, TRF, batched), with its
    two-anchor history carried."""

    def __init__(self, site: _Site) -> None:
        self.site = site
        p = site.params
        self.solver = Solver(TwrSolver(p.solver).value)
        start = np.array(p.start_m) if p.start_m else None
        self.cfg = HistoryConfig(solver=self.solver, bounds_m=site.bounds, start_m=start)
        self.history = History.start(self.cfg, site.dims) if p.history else None

    def solve(self, e: Epochs) -> FixBatch:
        s = self.site
        sigma = np.sqrt(e.var_m2)
        if self.history is None:
            return solve(s.anchors_m, e.range_m, solver=self.solver, dims=s.dims, sigma_m=sigma,
                         bounds_m=s.bounds, min_meas=None)
        fb, self.history = solve_carried(s.anchors_m, e.range_m, self.cfg, self.history,
                                         dims=s.dims, sigma_m=sigma)
        return fb


class _TagTrack:
    """One tag's twr-ekf, started at the first of its first full epochs that solves; with
    ``smooth`` the filter's steps of the epochs not yet handed out, for the smoother."""

    def __init__(self, site: _Site, smooth: bool) -> None:
        self.site, self.smooth = site, smooth
        p = site.params
        self.cfg = EkfConfig(accel_psd_m2_s3=p.accel_psd_m2_s3, gate_sigma=p.gate_sigma,
                             reset_after=p.reset_after, range_bias_sigma_m=p.range_bias_sigma_m,
                             range_bias_walk_m_sqrt_s=p.range_bias_walk_m_sqrt_s,
                             huber_k=p.huber_k)
        self.ekf: TwrEkf | None = None
        self.tried = 0  # full epochs tried as the start
        self.bias: tuple[float, float] | None = None  # the latest (range bias, 1-sigma), m
        self._track: list[EkfTrack] = []
        self._steps: list[EkfSteps] = []

    def _start(self, e: Epochs) -> int | None:
        """Return the epoch the filter starts at (None: not in these), trying full epochs."""
        s = self.site
        if self.tried >= _START_TRIES:
            return None
        full = np.flatnonzero(np.isfinite(e.range_m).sum(axis=1) >= s.dims + 1)
        full = full[:_START_TRIES - self.tried]
        if not full.size:
            return None
        first = solve_batched(s.anchors_m, e.range_m[full], dims=s.dims,
                              sigma_m=np.sqrt(e.var_m2[full]))
        ok = np.flatnonzero(first.ok)
        if not ok.size:
            self.tried += full.size
            return None
        self.tried = _START_TRIES
        self.ekf = TwrEkf(s.anchors_m, first.xyz_m[ok[0]], dims=s.dims, cfg=self.cfg,
                          history=self.smooth)
        return int(full[ok[0]])

    def solve(self, e: Epochs) -> FixBatch:
        """Return the filter's fixes of these epochs (the smoother's come from :meth:`held`)."""
        i0 = 0 if self.ekf is not None else self._start(e)
        if i0 is None or self.ekf is None:
            return _empty(len(e))
        r, v = e.arriving()
        track, steps = self.ekf.run(e.t_ns[i0:], e.trigger[i0:], r[i0:], v[i0:])
        if len(track.range_bias_m):
            self.bias = float(track.range_bias_m[-1]), float(track.range_bias_sigma_m[-1])
        if steps is not None:
            self._track.append(track)
            self._steps.append(steps)
        return concat_fixes([_empty(i0), track.fixes])

    def held(self) -> tuple[EkfTrack, EkfSteps] | None:
        """Return the filter's track and steps of its held epochs (the tag's last ones)."""
        if not self._steps:
            return None
        if len(self._steps) > 1:
            track = EkfTrack(concat_fixes([t.fixes for t in self._track]),
                             *(np.concatenate([getattr(t, f) for t in self._track])
                               for f in ("range_bias_m", "range_bias_sigma_m")))
            self._track, self._steps = [track], [EkfSteps.concat(self._steps)]
        return self._track[0], self._steps[0]

    def drop(self, k: int) -> None:
        """Forget the filter's first ``k`` held epochs (handed out)."""
        held = self.held()
        if k <= 0 or held is None:
            return
        t, s = held
        keep = slice(k, None)
        self._track = [EkfTrack(_rows(t.fixes, keep), t.range_bias_m[keep],
                                t.range_bias_sigma_m[keep])]
        self._steps = [s.rows(keep)]


def _measurements(ep: Epochs, fb: FixBatch, anchors_m: np.ndarray, dims: int,
                  ekf: bool) -> pd.DataFrame:
    """Return a row per fix per range used: fix, anchor, range_m, sigma_m, gated, residual_m."""
    used = np.isfinite(ep.range_m)
    if ekf:  # the tracker uses the arriving range only
        used = np.zeros_like(used)
        used[np.arange(len(ep)), ep.trigger] = True
    fix, col = np.nonzero(used)
    pos = np.nan_to_num(fb.xyz_m[:, :dims])
    res = range_residuals_m(pos, anchors_m[:, :dims], np.nan_to_num(ep.range_m))
    gated = fb.status[fix] == FixStatus.RESIDUAL_GATE.value
    return pd.DataFrame({
        "fix": fix.astype(np.int64),
        "anchor": pd.Categorical.from_codes(col, categories=pd.Index(list(ep.anchors))),
        "range_m": ep.range_m[fix, col], "sigma_m": np.sqrt(ep.var_m2[fix, col]),
        "gated": gated, "residual_m": np.where(fb.ok[fix], res[fix, col], np.nan),
    })


def _concat_epochs(a: Epochs, b: Epochs) -> Epochs:
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(a, name), getattr(b, name)])

    return Epochs(cat("t_ns"), cat("tag"), a.anchors, cat("range_m"), cat("var_m2"),
                  cat("age_ns"), cat("trigger"), cat("seq"))


class TwrStream:
    """A TWR method over a log fed window by window: :meth:`feed` a window's tables in
    host-time order, :meth:`flush` at the end; their outputs, concatenated, are the
    method's fixes. ``source`` is where the ranges come from (exchanges or the ranges
    table, resolved: not "auto"); ``smooth`` runs twr-smooth with a lag of ``lag_ns``."""

    def __init__(self, survey: Survey, params: TwrParams, source: RangeSource, *,
                 tag: str | None = None, smooth: bool = False, lag_ns: int = 0) -> None:
        self.params, self.tag, self.source = params, tag, RangeSource(source)
        if self.source is RangeSource.AUTO:
            raise MethodError("TwrStream needs the range source resolved: exchanges or ranges")
        self.survey = survey
        self.anchors = twr_anchors(survey, params)
        self.site = _Site(survey.positions(list(self.anchors)), survey.dimensions,
                          _bounds(survey, params), params)
        self.ekf = TwrSolver(params.solver) is TwrSolver.EKF
        self.smooth = smooth and self.ekf
        self.lag_ns = int(lag_ns) if self.smooth else 0
        self.exchanges = ExchangeStream(int(params.max_exchange_ms * 1e6))
        self.builder = EpochBuilder(self.anchors, window_ns=int(params.window_ms * 1e6),
                                    default_var_m2=params.sigma_m**2)
        self._tags: dict[str, _TagFixes | _TagTrack] = {}
        self._held: tuple[Epochs, FixBatch] | None = None
        self.timer = StageTimer()
        self._counts = {"ranges": 0, "epochs": 0, "ranges_dropped": 0, "fixes_ok": 0}
        self._tag_ranges = 0

    @property
    def counts(self) -> dict[str, int]:
        """Return the counts so far: exchanges (from exchanges), ranges, epochs, dropped
        ranges and ok fixes handed out."""
        head = {"exchanges": self.exchanges.exchanges} if self.source is RangeSource.EXCHANGES \
            else {}
        return {**head, **self._counts}

    def _ranges(self, rx: pd.DataFrame | None, tx: pd.DataFrame | None,
                ranges: pd.DataFrame | None, end_ns: int | None) -> pd.DataFrame:
        """Return the window's ranges of the chosen tag and anchors, calibrated."""
        p = self.params
        if self.source is RangeSource.EXCHANGES:
            if rx is None or tx is None:
                raise MethodError("the exchanges need the rx and tx tables")
            ex = self.exchanges.push(rx, tx, end_ns)
            table = exchange_ranges(ex, scheme=p.scheme, sigma_m=p.sigma_m)
        else:
            if ranges is None:
                raise MethodError("the ranges source needs the ranges table")
            table = ranges
        self._counts["ranges"] += len(table)
        if self.tag is not None:
            table = table[table["tag"].astype(str) == self.tag]
        self._tag_ranges += len(table)
        names = table["anchor"].astype(str)
        # Ranges from surveyed anchors left out by twr.anchors are dropped; ranges from an
        # anchor missing from the survey stay, and the epochs refuse them by name.
        table = table[~names.isin(self.survey.anchors) | names.isin(self.anchors)]
        if p.calibrate and len(table):
            table = correct_ranges(table, self.survey)
        return table

    def feed(self, rx: pd.DataFrame | None = None, tx: pd.DataFrame | None = None,
             ranges: pd.DataFrame | None = None, end_ns: int | None = None,
             progress: Progress | None = None) -> PipelineOutput:
        """Return the fixes this window hands out (its rows before ``end_ns``, the window's
        end; None: the last window, nothing after it)."""
        with self.timer.stage("ranges+epochs"):
            ep = self.builder.push(self._ranges(rx, tx, ranges, end_ns))
        self._counts["epochs"] += len(ep)
        self._counts["ranges_dropped"] += ep.dropped
        with self.timer.stage("solve"):
            fb = self._solve(ep, progress)
            if not self.smooth:
                return self._output(ep, fb)
            held = (ep, fb) if self._held is None else (
                _concat_epochs(self._held[0], ep), concat_fixes([self._held[1], fb]))
            self._held = held
            if end_ns is None:
                return self._release(None)
            return self._release(int(end_ns) - self.lag_ns)

    def flush(self) -> PipelineOutput:
        """Return the fixes still held (the stream has ended); MethodError when the log
        gave no ranges (of the tag)."""
        if self.source is RangeSource.EXCHANGES and not self.exchanges.finals:
            raise MethodError("no DS-TWR exchanges (RX FINAL lines) in this log")
        if self.source is RangeSource.RANGES and not self._counts["ranges"]:
            raise MethodError(no_ranges_message(self.params.source))
        if self.tag is not None and not self._tag_ranges:
            raise MethodError(f"no ranges of tag {self.tag!r}")
        self.exchanges.report()
        return self._release(None) if self._held is not None else self._output(*self._none())

    def report(self, logger: logging.Logger) -> None:
        """Log each tracked tag's range bias at the end, and the epochs and ok fixes."""
        for name, t in self._tags.items():
            if isinstance(t, _TagTrack) and t.bias is not None and t.cfg.has_bias:
                logger.info("twr-ekf: tag %s range bias %+.3f +- %.3f m at the end", name,
                            *t.bias)
        logger.info("twr %s: %d epochs, %d fixes ok", TwrSolver(self.params.solver).value,
                    self._counts["epochs"], self._counts["fixes_ok"])

    def _none(self) -> tuple[Epochs, FixBatch]:
        k = len(self.anchors)
        nothing = np.empty(0, dtype=np.int64)
        return Epochs(nothing, np.empty(0, dtype=object), self.anchors, np.empty((0, k)),
                      np.empty((0, k)), np.empty((0, k), dtype=np.int64), nothing,
                      nothing), _empty(0)

    def _solve(self, ep: Epochs, progress: Progress | None) -> FixBatch:
        """Return one fix per epoch (the filter's, for the smoother) by each tag's solver."""
        fb = _empty(len(ep))
        parts = {f: getattr(fb, f) for f in _FIELDS}
        tags = pd.unique(ep.tag)
        for k, name in enumerate(tags):
            rows = np.flatnonzero(ep.tag == name)
            solver = self._tags.get(name)
            if solver is None:
                solver = _TagTrack(self.site, self.smooth) if self.ekf else _TagFixes(self.site)
                self._tags[name] = solver
            one = solver.solve(ep.select(rows))
            for f, arr in parts.items():
                arr[rows] = getattr(one, f)
            if progress is not None:
                progress("solve", k + 1, len(tags))
        return FixBatch(**parts)

    def _release(self, cut_ns: int | None) -> PipelineOutput:
        """Return the held epochs before ``cut_ns`` (None: all), smoothed over the held ones."""
        assert self._held is not None
        ep, fb = self._held
        n_out = len(ep) if cut_ns is None else int(np.searchsorted(ep.t_ns, cut_ns, "left"))
        parts = {f: getattr(fb, f).copy() for f in _FIELDS}
        going: list[tuple[_TagTrack, np.ndarray, tuple[EkfTrack, EkfSteps]]] = []
        for name in pd.unique(ep.tag):
            track = self._tags[name]
            assert isinstance(track, _TagTrack)
            rows = np.flatnonzero(ep.tag == name)
            held = track.held()
            if held is None or rows[0] >= n_out:
                continue  # none of the tag's epochs goes out: its smoothing can wait
            going.append((track, rows[len(rows) - len(held[1].boundary):], held))
        if going:  # one smoother pass over the tags whose epochs go out
            tracks = smoothed_many([h[0] for _, _, h in going], [h[1] for _, _, h in going],
                                   going[0][0].cfg, self.site.dims)
            for (track, mine, _), smooth in zip(going, tracks):
                for f, arr in parts.items():
                    arr[mine] = getattr(smooth.fixes, f)
                track.drop(int((mine < n_out).sum()))
        done, rest = np.arange(n_out), np.arange(n_out, len(ep))
        self._held = (ep.select(rest), _rows(fb, rest))
        return self._output(ep.select(done), _rows(FixBatch(**parts), done))

    def _output(self, ep: Epochs, fb: FixBatch) -> PipelineOutput:
        self._counts["fixes_ok"] += int(fb.ok.sum())
        s = self.site
        meas = _measurements(ep, fb, s.anchors_m, s.dims, self.ekf)
        return PipelineOutput(dims=s.dims, t_ns=ep.t_ns, tag=ep.tag.astype(str), seq=ep.seq,
                              fixes=fb, n_anchors=fb.n_meas.copy(), measurements=meas,
                              clock_traces=pd.DataFrame(), counts={}, timings_s={})


def resolve_source(params: TwrParams, has_final: bool) -> RangeSource:
    """Return where the ranges come from: ``params.source``, or for "auto" the exchanges
    when the log has RX FINAL lines, else its ranges table."""
    source = RangeSource(params.source)
    if source is RangeSource.AUTO:
        return RangeSource.EXCHANGES if has_final else RangeSource.RANGES
    return source


#: The columns of the rx and tx tables the exchanges read (the others are not decoded).
EXCHANGE_READS = {"rx": ("node", "frame", "src", "seq", "ts", "poll_tx_ts", "resp_rx_ts",
                         "final_tx_ts", "rxp_dbm", "fpp_dbm"),
                  "tx": ("node", "frame", "dst", "seq", "ts")}


class TwrWindows:
    """A TWR method as a streamed replay's window consumer: the tables (and columns) it
    reads, :meth:`feed` each window's tables, :meth:`flush` at the end, ``lag_ns`` how far
    behind the window's start its fixes may be (twr-smooth's lag, else 0)."""

    def __init__(self, survey: Survey, config: MethodConfig, source: RangeSource,
                 tag: str | None = None) -> None:
        smooth = config.track.mode is TrackMode.SMOOTH
        self.stream = TwrStream(survey, config.twr, source, tag=tag, smooth=smooth,
                                lag_ns=int(config.twr.smooth_lag_s * 1e9))
        self.lag_ns = self.stream.lag_ns
        exchanges = self.stream.source is RangeSource.EXCHANGES
        self.tables = frozenset(EXCHANGE_READS) if exchanges else frozenset({"ranges"})
        self.columns: dict[str, tuple[str, ...]] = dict(EXCHANGE_READS) if exchanges else {}

    @property
    def counts(self) -> dict[str, int]:
        """Return the stream's counts so far."""
        return self.stream.counts

    def feed(self, tables: Mapping[str, pd.DataFrame], end_ns: int) -> list[PipelineOutput]:
        """Return the fixes the window ending at ``end_ns`` hands out."""
        return [self.stream.feed(tables.get("rx"), tables.get("tx"), tables.get("ranges"),
                                 end_ns)]

    def flush(self) -> list[PipelineOutput]:
        """Return the fixes still held when the log ends (and log the stream's summary)."""
        out = self.stream.flush()
        self.stream.report(_log)
        return [out]

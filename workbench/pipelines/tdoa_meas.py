"""Measurement-layer TDoA pipeline: logs that already hold TDoA differences (the tdoa table).

Such logs (an imported Crazyflie recording, say) carry one anchor pair per sample,
so no single sample fixes a position. Per tag, every ``fix_interval_ms`` the samples
of a ``window_ms`` window (the newest ``max_meas`` of them) form one fix: the
physical gate drops differences longer than their baseline (a timestamp wrap fault
gives tens of metres), a robust loss down-weights the rest of the outliers, and the
residual gate drops what still does not fit.

The windows stream (:class:`WindowFixes`): each tag's windows keep the grid of its first
sample, a window is solved once the log has passed its end, and its fix is handed out once
no later window can have an older newest sample, so the fixes come in the whole log's order.
:func:`run_measurements` is that stream fed the whole table at once. Each window is solved
in a batch of its own width (its sample count rounded up to a multiple of 8), so that its
fix does not depend on which other windows share its batch: the same bits whole or streamed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from workbench.epochs.tables import codes_of
from workbench.measurements.tdoa import TdoaBatch, distinct_anchors
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig, WindowParams
from workbench.pipelines.output import PipelineOutput, StageTimer, measurement_frame
from workbench.pipelines.solve import Progress, predicted_ddiff_m, solve_fixes
from workbench.solvers.fixes import FixBatch
from workbench.solvers.tdoa import gate_physical

#: A window's batch is its sample count rounded up to a multiple of this (at most max_meas).
_WIDTH_STEP = 8
#: The sample columns of :func:`known_samples`, with their dtypes.
_SAMPLE_COLUMNS = {"t_ns": np.int64, "a": np.int64, "b": np.int64, "ddiff_m": float,
                   "var_m2": float}


def window_bounds(t_ns: np.ndarray, params: WindowParams, origin_ns: int, k_from: int,
                  k_to: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (left, right, k) of the non-empty windows k_from <= k < k_to of one tag: window
    k holds the samples t_ns[left:right] in [origin + k * interval, ... + window).

    ``t_ns`` (n,) sorted sample times; ``origin_ns`` the tag's first sample time.
    """
    window, step = int(params.window_ms * 1e6), int(params.fix_interval_ms * 1e6)
    k = np.arange(k_from, max(k_to, k_from), dtype=np.int64)
    starts = origin_ns + k * step
    left = np.searchsorted(t_ns, starts, side="left")
    right = np.searchsorted(t_ns, starts + window, side="left")
    keep = right > left
    return left[keep], right[keep], k[keep]


def _newest_slots(left: np.ndarray, right: np.ndarray, p: int) -> np.ndarray:
    """Return (m, p) the newest p sample indices of each window [left, right), -1 padding
    in front."""
    idx = right[:, None] - p + np.arange(p)[None, :]
    return np.where(idx >= left[:, None], idx, -1)


def known_samples(tdoa: pd.DataFrame, survey: Survey, tag: str | None
                  ) -> tuple[pd.DataFrame, int]:
    """Return (samples of surveyed anchor pairs sorted by tag and time, unsurveyed count),
    of tag ``tag`` only if one is given (none: an empty frame)."""
    anchors = tuple(survey.anchors)
    df = pd.DataFrame(
        {
            "t_ns": tdoa["t_ns"].to_numpy(np.int64),
            "tag": tdoa["tag"].astype(str).to_numpy(),
            "a": codes_of(tdoa["anchor_a"], anchors),
            "b": codes_of(tdoa["anchor_b"], anchors),
            "ddiff_m": tdoa["ddiff_m"].to_numpy(float),
            "var_m2": tdoa["var_m2"].to_numpy(float),
        }
    )
    if tag is not None:
        df = df[df["tag"] == tag]
    known = (df["a"] >= 0) & (df["b"] >= 0) & np.isfinite(df["ddiff_m"])
    return df[known].sort_values(["tag", "t_ns"], kind="stable").reset_index(drop=True), int(
        (~known).sum()
    )


def tdoa_samples(tdoa: pd.DataFrame, survey: Survey, tag: str | None) -> tuple[pd.DataFrame, int]:
    """Return (samples of surveyed anchor pairs sorted by tag and time, unsurveyed count)."""
    if not len(tdoa):
        raise MethodError(NO_TDOA)
    if tag is not None and tag not in set(tdoa["tag"].astype(str)):
        raise MethodError(missing_tag(tag, set(tdoa["tag"].astype(str))))
    return known_samples(tdoa, survey, tag)


NO_TDOA = ("the log has no tdoa rows; measurement-layer methods need TDoA differences "
           "(an imported dataset); use a forward-TDoA method for radio logs")
NO_SURVEYED = "no tdoa row names two surveyed anchors"


def missing_tag(tag: str, tags: set[str]) -> str:
    """Return the message for a tag without tdoa rows."""
    return f"tag {tag!r} has no tdoa rows; tags: {', '.join(sorted(tags))}"


def _batch(
    s: dict[str, np.ndarray], idx: np.ndarray, anchors_m: np.ndarray, dims: int,
    config: MethodConfig
) -> TdoaBatch:
    """Return the padded TDoA batch of the windows ``idx`` of samples ``s``, physically gated."""
    pad = idx < 0
    safe = np.maximum(idx, 0)
    a = np.where(pad, -1, s["a"][safe])
    b = np.where(pad, -1, s["b"][safe])
    measured = np.where(pad, np.nan, s["ddiff_m"][safe])
    var = s["var_m2"][safe]
    sigma = np.where(np.isfinite(var) & (var > 0), np.sqrt(np.abs(var)), config.window.sigma_m)
    gated = np.zeros(a.shape, dtype=bool)
    if config.gating.physical:
        gated = ~pad & ~gate_physical(
            anchors_m, a, b, measured, config.gating.physical_margin_m, dims=dims
        )
    dd = np.where(gated, np.nan, measured)
    n_anchors = distinct_anchors(a, b, ~pad & ~gated, len(anchors_m))
    return TdoaBatch(a, b, dd, measured, np.where(pad, 1.0, sigma), None, gated, n_anchors)


def _take(fixes: FixBatch, idx: np.ndarray) -> FixBatch:
    return FixBatch(fixes.xyz_m[idx], fixes.cov_m2[idx], fixes.residual_rms_m[idx],
                    fixes.n_meas[idx], fixes.status[idx])


@dataclass
class _TagWindows:
    """One tag's windows still to come: the grid origin (its first sample), the first window
    not handed out, the samples from that window's start on (columns of known_samples) and
    the number of the first of them among the tag's samples (to count each gated sample
    once, though windows overlap)."""

    origin_ns: int
    k_next: int = 0
    samples: dict[str, np.ndarray] = field(default_factory=dict)
    first_id: int = 0
    counted_to: int = 0  # sample numbers below this are counted already


@dataclass(frozen=True)
class _Ready:
    """Windows handed out by one call, over every tag: idx (m, P) rows of ``samples`` (-1
    padding in front), newest (m,) their newest sample's time, tag (m,)."""

    samples: dict[str, np.ndarray]
    idx: np.ndarray
    newest_ns: np.ndarray
    first_ns: np.ndarray
    tag: np.ndarray


class WindowFixes:
    """The windowed fixes of ``tdoa-meas`` over consecutive pieces of the tdoa table:
    :meth:`feed` the samples of each piece of host time (known_samples' frame) with the
    piece's end, then once with ``end_ns=None``; :attr:`counts` run_measurements' counts."""

    def __init__(self, survey: Survey, config: MethodConfig) -> None:
        self.survey, self.config, self.params = survey, config, config.window
        self.anchors = tuple(survey.anchors)
        self.anchors_m, self.dims = survey.positions(list(self.anchors)), survey.dimensions
        self.bounds = (survey.bounds_m(config.solver.bounds_margin_m)
                       if config.solver.bounds_margin_m >= 0 else None)
        self.window_ns = int(self.params.window_ms * 1e6)
        self.step_ns = int(self.params.fix_interval_ms * 1e6)
        self.tags: dict[str, _TagWindows] = {}
        self.counts = dict.fromkeys(("tdoa_samples", "tdoa_samples_unsurveyed", "fixes",
                                     "samples_gated_physical", "samples_gated_residual",
                                     "fixes_gated_residual"), 0)

    def feed(self, df: pd.DataFrame, unsurveyed: int, end_ns: int | None,
             timer: StageTimer | None = None, progress: Progress | None = None
             ) -> tuple[PipelineOutput, np.ndarray] | None:
        """Return (the fixes the samples ``df`` make final, in the whole log's order; the
        time of each fix's oldest sample (n,) ns), or None for no fix. ``df``: the samples
        (:func:`known_samples`) of host time up to ``end_ns`` (None: the log's end), after
        those fed before."""
        timer = timer or StageTimer()
        self.counts["tdoa_samples"] += len(df)
        self.counts["tdoa_samples_unsurveyed"] += unsurveyed
        with timer.stage("windows"):
            self._append(df)
            ready = self._ready(end_ns)
        if ready is None:
            return None
        return self._solve(ready, timer, progress)

    def _append(self, df: pd.DataFrame) -> None:
        if not len(df):
            return
        tags = df["tag"].to_numpy().astype(str)
        t_ns = df["t_ns"].to_numpy(np.int64)
        for name in np.unique(tags).tolist():
            rows = np.flatnonzero(tags == name)
            rows = rows[np.argsort(t_ns[rows], kind="stable")]
            new = {c: df[c].to_numpy(t)[rows] for c, t in _SAMPLE_COLUMNS.items()}
            st = self.tags.get(name)
            if st is None:
                st = self.tags[name] = _TagWindows(int(new["t_ns"][0]))
            st.samples = (new if not st.samples else
                          {c: np.concatenate([st.samples[c], new[c]]) for c in new})

    def _ready(self, end_ns: int | None) -> _Ready | None:
        """Return the windows to hand out now, and drop the samples no window needs."""
        release = None if end_ns is None else end_ns - self.window_ns
        parts, tags, width, base = [], [], 0, 0
        for name in sorted(self.tags):
            st = self.tags[name]
            if not st.samples or not len(st.samples["t_ns"]):
                continue
            t = st.samples["t_ns"]
            last = int(t[-1]) if release is None else release
            k_to = (last - st.origin_ns) // self.step_ns + 1
            left, right, k = window_bounds(t, self.params, st.origin_ns, st.k_next, k_to)
            out = len(k) if release is None else int(np.searchsorted(t[right - 1], release,
                                                                     side="right"))
            st.k_next = int(k[out]) if out < len(k) else max(k_to, st.k_next)
            if out:
                parts.append((st, left[:out], right[:out], base))
                tags.append(np.full(out, name, dtype=object))
                width = max(width, int(self._widths(right[:out] - left[:out]).max()))
                base += len(t)
        if not parts:
            return None
        samples = {c: np.concatenate([st.samples[c] for st, *_ in parts]) for c in _SAMPLE_COLUMNS}
        slots = [(_newest_slots(lo, hi, width), off) for _, lo, hi, off in parts]
        idx = np.concatenate([np.where(i >= 0, i + off, -1) for i, off in slots])
        self._count_gated(parts, samples, idx)
        for st, *_ in parts:
            self._drop(st)
        newest = samples["t_ns"][idx[:, -1]]
        first = samples["t_ns"][np.where(idx >= 0, idx, idx[:, -1:]).min(axis=1)]
        order = np.argsort(newest, kind="stable")
        tag = np.concatenate(tags)
        return _Ready(samples, idx[order], newest[order], first[order], tag[order])

    def _widths(self, n: np.ndarray) -> np.ndarray:
        """Return (m,) the batch width of windows of ``n`` (m,) samples: the newest
        max_meas of them, rounded up to a multiple of ``_WIDTH_STEP`` (at most max_meas)."""
        used = np.minimum(n, self.params.max_meas)
        return np.minimum(-(-used // _WIDTH_STEP) * _WIDTH_STEP, self.params.max_meas)

    def _count_gated(self, parts: list[tuple[_TagWindows, np.ndarray, np.ndarray, int]],
                     samples: dict[str, np.ndarray], idx: np.ndarray) -> None:
        """Count the physically gated samples of the windows out, each sample once."""
        if not self.config.gating.physical:
            return
        s = samples
        bad = ~gate_physical(self.anchors_m, s["a"][:, None], s["b"][:, None],
                             s["ddiff_m"][:, None], self.config.gating.physical_margin_m,
                             dims=self.dims)[:, 0]
        used = np.zeros(len(bad), bool)
        used[idx[idx >= 0]] = True
        for st, _, hi, off in parts:
            n = len(st.samples["t_ns"])
            ids = st.first_id + np.arange(n)
            mine = used[off:off + n] & bad[off:off + n] & (ids >= st.counted_to)
            self.counts["samples_gated_physical"] += int(mine.sum())
            st.counted_to = st.first_id + int(hi[-1])

    def _drop(self, st: _TagWindows) -> None:
        """Drop the samples before the tag's next window."""
        cut = int(np.searchsorted(st.samples["t_ns"], st.origin_ns + st.k_next * self.step_ns,
                                  side="left"))
        if cut:
            st.samples = {c: v[cut:] for c, v in st.samples.items()}
            st.first_id += cut

    def _solve(self, ready: _Ready, timer: StageTimer, progress: Progress | None
               ) -> tuple[PipelineOutput, np.ndarray]:
        """Return the fixes of the windows, each solved in a batch of its own width."""
        idx, cfg = ready.idx, self.config
        with timer.stage("windows"):
            batch = _batch(ready.samples, idx, self.anchors_m, self.dims, cfg)
        width = self._widths((idx >= 0).sum(axis=1))
        parts, order = [], []
        with timer.stage("solve"):
            for w in np.unique(width).tolist():
                rows = np.flatnonzero(width == w)
                part = batch.rows(rows)
                cols = slice(part.pair_a.shape[1] - w, None)
                narrow = TdoaBatch(part.pair_a[:, cols], part.pair_b[:, cols],
                                   part.ddiff_m[:, cols], part.measured_m[:, cols],
                                   part.sigma_m[:, cols], None, part.gated[:, cols],
                                   part.n_anchors)
                no_toa = np.empty((len(rows), 0))
                parts.append(solve_fixes(self.anchors_m, self.dims, narrow, no_toa, no_toa,
                                         cfg.solver, cfg.gating, self.bounds, progress))
                order.append(rows)
        at = np.empty(len(idx), np.int64)
        at[np.concatenate(order)] = np.arange(len(idx))
        whole = parts[0] if len(parts) == 1 else FixBatch(
            *(np.concatenate([getattr(p, f) for p in parts])
              for f in ("xyz_m", "cov_m2", "residual_rms_m", "n_meas", "status")))
        fixes = _take(whole, at)
        return self._output(ready, batch, fixes), ready.first_ns

    def _output(self, ready: _Ready, batch: TdoaBatch, fixes: FixBatch) -> PipelineOutput:
        resid = batch.measured_m - predicted_ddiff_m(
            self.anchors_m, self.dims, fixes.xyz_m, batch.pair_a, batch.pair_b)
        ok = fixes.status == "ok"
        self.counts["fixes"] += len(fixes.status)
        self.counts["samples_gated_residual"] += int(
            (batch.used.sum(axis=1) - fixes.n_meas)[ok].sum())
        self.counts["fixes_gated_residual"] += int((fixes.status == "residual_gate").sum())
        details = measurement_frame(self.anchors, batch.pair_a, batch.pair_b, batch.measured_m,
                                    batch.sigma_m, batch.gated, resid)
        return PipelineOutput(self.dims, ready.newest_ns, ready.tag,
                              np.full(len(ready.tag), -1, dtype=np.int64), fixes,
                              batch.n_anchors, details, pd.DataFrame(), {})


def run_measurements(
    tdoa: pd.DataFrame,
    survey: Survey,
    config: MethodConfig,
    tag: str | None = None,
    progress: Progress | None = None,
) -> PipelineOutput:
    """Return windowed fixes of the TDoA samples ``tdoa`` (the log's tdoa table): the
    stream of :class:`WindowFixes` fed the whole table."""
    timer = StageTimer()
    with timer.stage("samples"):
        df, unsurveyed = tdoa_samples(tdoa, survey, tag)
    if not len(df):
        raise MethodError(NO_SURVEYED)
    stream = WindowFixes(survey, config)
    done = stream.feed(df, unsurveyed, None, timer, progress)
    assert done is not None  # a sample makes a window
    return replace(done[0], counts=dict(stream.counts), timings_s=timer.seconds)

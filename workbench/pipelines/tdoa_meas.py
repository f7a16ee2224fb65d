"""Measurement-layer TDoA pipeline: logs that already hold TDoA differences (the tdoa table).

Such logs (an imported Crazyflie recording, say) carry one anchor pair per sample,
so no single sample fixes a position. Per tag, every ``fix_interval_ms`` the samples
of a ``window_ms`` window (the newest ``max_meas`` of them) form one fix: the
physical gate drops differences longer than their baseline (a timestamp wrap fault
gives tens of metres), a robust loss down-weights the rest of the outliers, and the
residual gate drops what still does not fit.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.epochs.tables import codes_of
from workbench.measurements.tdoa import TdoaBatch, distinct_anchors
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig, WindowParams
from workbench.pipelines.output import PipelineOutput, StageTimer, measurement_frame
from workbench.pipelines.solve import Progress, predicted_ddiff_m, solve_fixes
from workbench.solvers.tdoa import gate_physical


def window_index(t_ns: np.ndarray, params: WindowParams) -> tuple[np.ndarray, np.ndarray]:
    """Return (idx (m, P) sample indices, -1 padding; newest (m,)) of each non-empty window.

    ``t_ns`` (n,) sorted sample times of one tag. Window k holds the samples in
    [t0 + k * interval, t0 + k * interval + window): with window = interval every sample
    is in exactly one window.
    """
    window, step = int(params.window_ms * 1e6), int(params.fix_interval_ms * 1e6)
    starts = np.arange(int(t_ns[0]), int(t_ns[-1]) + 1, step, dtype=np.int64)
    left = np.searchsorted(t_ns, starts, side="left")
    right = np.searchsorted(t_ns, starts + window, side="left")
    keep = right > left
    left, right = left[keep], right[keep]
    p = int(min((right - left).max(initial=1), params.max_meas))
    idx = right[:, None] - p + np.arange(p)[None, :]
    idx = np.where(idx >= left[:, None], idx, -1)
    return idx, right - 1


def tdoa_samples(tdoa: pd.DataFrame, survey: Survey, tag: str | None) -> tuple[pd.DataFrame, int]:
    """Return (samples of surveyed anchor pairs sorted by tag and time, unsurveyed count)."""
    if not len(tdoa):
        raise MethodError(
            "the log has no tdoa rows; measurement-layer methods need TDoA differences "
            "(an imported dataset); use a forward-TDoA method for radio logs"
        )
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
        if tag not in set(df["tag"]):
            raise MethodError(
                f"tag {tag!r} has no tdoa rows; tags: {', '.join(sorted(set(df['tag'])))}"
            )
        df = df[df["tag"] == tag]
    known = (df["a"] >= 0) & (df["b"] >= 0) & np.isfinite(df["ddiff_m"])
    return df[known].sort_values(["tag", "t_ns"], kind="stable").reset_index(drop=True), int(
        (~known).sum()
    )


def _windows(df: pd.DataFrame, params: WindowParams) -> tuple[np.ndarray, np.ndarray]:
    """Return (idx (m, P) sample rows, -1 padding; newest (m,)) over every tag, time-ordered."""
    parts, newest = [], []
    for _, rows in df.groupby("tag", sort=True).indices.items():
        idx, last = window_index(df["t_ns"].to_numpy()[rows], params)
        parts.append(np.where(idx >= 0, rows[np.maximum(idx, 0)], -1))
        newest.append(rows[last])
    p = max(x.shape[1] for x in parts)
    idx = np.concatenate(
        [np.pad(x, ((0, 0), (0, p - x.shape[1])), constant_values=-1) for x in parts]
    )
    last = np.concatenate(newest)
    order = np.argsort(df["t_ns"].to_numpy()[last], kind="stable")
    return idx[order], last[order]


def _batch(
    df: pd.DataFrame, idx: np.ndarray, anchors_m: np.ndarray, dims: int, config: MethodConfig
) -> TdoaBatch:
    """Return the padded TDoA batch of the windows ``idx``, physically gated."""
    pad = idx < 0
    safe = np.maximum(idx, 0)
    a = np.where(pad, -1, df["a"].to_numpy()[safe])
    b = np.where(pad, -1, df["b"].to_numpy()[safe])
    measured = np.where(pad, np.nan, df["ddiff_m"].to_numpy()[safe])
    var = df["var_m2"].to_numpy()[safe]
    sigma = np.where(np.isfinite(var) & (var > 0), np.sqrt(np.abs(var)), config.window.sigma_m)
    gated = np.zeros(a.shape, dtype=bool)
    if config.gating.physical:
        gated = ~pad & ~gate_physical(
            anchors_m, a, b, measured, config.gating.physical_margin_m, dims=dims
        )
    dd = np.where(gated, np.nan, measured)
    n_anchors = distinct_anchors(a, b, ~pad & ~gated, len(anchors_m))
    return TdoaBatch(a, b, dd, measured, np.where(pad, 1.0, sigma), None, gated, n_anchors)


def run_measurements(
    tdoa: pd.DataFrame,
    survey: Survey,
    config: MethodConfig,
    tag: str | None = None,
    progress: Progress | None = None,
) -> PipelineOutput:
    """Return windowed fixes of the TDoA samples ``tdoa`` (the log's tdoa table)."""
    timer = StageTimer()
    anchors = tuple(survey.anchors)
    anchors_m, dims = survey.positions(list(anchors)), survey.dimensions
    with timer.stage("windows"):
        df, unsurveyed = tdoa_samples(tdoa, survey, tag)
        if not len(df):
            raise MethodError("no tdoa row names two surveyed anchors")
        idx, newest = _windows(df, config.window)
        batch = _batch(df, idx, anchors_m, dims, config)
    bounds = (
        survey.bounds_m(config.solver.bounds_margin_m)
        if config.solver.bounds_margin_m >= 0
        else None
    )
    with timer.stage("solve"):
        no_toa = np.empty((len(idx), 0))
        fixes = solve_fixes(
            anchors_m, dims, batch, no_toa, no_toa, config.solver, config.gating, bounds, progress
        )
    resid = batch.measured_m - predicted_ddiff_m(
        anchors_m, dims, fixes.xyz_m, batch.pair_a, batch.pair_b
    )
    used = batch.used.sum(axis=1)
    ok = fixes.status == "ok"
    counts = {
        "tdoa_samples": len(df),
        "tdoa_samples_unsurveyed": unsurveyed,
        "fixes": len(idx),
        "samples_gated_physical": int(np.unique(idx[batch.gated]).size),
        "samples_gated_residual": int((used - fixes.n_meas)[ok].sum()),
        "fixes_gated_residual": int((fixes.status == "residual_gate").sum()),
    }
    details = measurement_frame(
        anchors, batch.pair_a, batch.pair_b, batch.measured_m, batch.sigma_m, batch.gated, resid
    )
    return PipelineOutput(
        dims,
        df["t_ns"].to_numpy()[newest],
        df["tag"].to_numpy(dtype=object)[newest],
        np.full(len(idx), -1, dtype=np.int64),
        fixes,
        batch.n_anchors,
        details,
        pd.DataFrame(),
        counts,
        timer.seconds,
    )

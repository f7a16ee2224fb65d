"""What the viewer reads from one replay (:class:`MethodTrace`, in the sink's column names),
and the host-time -> sync-node-time map of its clock trace.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from workbench.model.survey import Survey

SyncMap = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, slots=True)
class MethodTrace:
    """What the sink needs from one replay, in the sink's own column names.

    ``estimates``: one row per fix (docs/methods.md, "Estimates table").
    ``clock``: one row per anchor per SYNC: t_ns, anchor, and any of t_sync_s,
    skew_ppm, sigma_skew_ppm, offset_resid_ns, sigma_offset_ns, innovation_ns.
    ``tdoa``: fix (row position in ``estimates``), anchor_a, anchor_b, ddiff_m
    (= |p - b| - |p - a|), optionally gated. ``ranges``: fix, anchor, range_m (TWR).
    ``survey``: the survey the replay used (None: the log's). ``snapshots``: a track's
    accepted snapshot fixes, in the estimates' columns (None: not a track, or not kept).
    """

    method: str
    estimates: pd.DataFrame
    clock: pd.DataFrame | None = None
    tdoa: pd.DataFrame | None = None
    ranges: pd.DataFrame | None = None
    survey: Survey | None = None
    snapshots: pd.DataFrame | None = None


def trace_of(result: Any) -> MethodTrace:
    """Return the MethodTrace of a :class:`workbench.replay.run.ReplayResult` (or a MethodTrace).

    The one place that knows the ReplayResult's attributes: ``method``, ``estimates``,
    ``clock_traces``, ``measurements`` (TDoA rows carry ddiff_m, TWR rows range_m) and
    ``snapshots``.
    """
    if isinstance(result, MethodTrace):
        return result
    meas = getattr(result, "measurements", None)
    has_rows = meas is not None and len(meas) > 0
    return MethodTrace(
        method=str(result.method),
        estimates=result.estimates,
        clock=getattr(result, "clock_traces", None),
        tdoa=meas if meas is not None and has_rows and "ddiff_m" in meas else None,
        ranges=meas if meas is not None and has_rows and "range_m" in meas else None,
        survey=getattr(result, "survey", None),
        snapshots=getattr(result, "snapshots", None),
    )


def sync_map(clock: pd.DataFrame | None) -> SyncMap | None:
    """Return host time (int ns) -> sync-node time (int ns since the first SYNC), or None.

    Built from the clock trace's (t_ns, t_sync_s) pairs, one per SYNC: linear between
    SYNCs, slope 1 beyond the first and last (a display timeline, not a clock model).
    """
    if clock is None or "t_sync_s" not in clock or not len(clock):
        return None
    pairs = clock[["t_ns", "t_sync_s"]].drop_duplicates("t_ns").sort_values("t_ns")
    x0 = int(pairs["t_ns"].iloc[0])
    xs = (pairs["t_ns"].to_numpy(np.int64) - x0).astype(float)
    ys = pairs["t_sync_s"].to_numpy(float) * 1e9

    def to_sync_ns(t_ns: np.ndarray) -> np.ndarray:
        rel = (np.asarray(t_ns, dtype=np.int64) - x0).astype(float)
        out = np.interp(rel, xs, ys)
        out = np.where(rel < xs[0], ys[0] + rel - xs[0], out)
        out = np.where(rel > xs[-1], ys[-1] + rel - xs[-1], out)
        return np.round(out).astype(np.int64)

    return to_sync_ns

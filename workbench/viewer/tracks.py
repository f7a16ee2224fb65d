"""The entities of a track method: velocity arrows, and innovation and gate series per pair.

A track's estimates carry its velocity (``vx_mps``, ``vy_mps``); its measurement rows carry,
per epoch per anchor pair, the innovation against the prediction (``residual_m``), its
predicted sigma and whether a gate rejected it. Per tag this adds:

* ``/METHOD/plan/TAG/velocity``: an arrow from each state along the velocity, as far as the
  tag moves in ``VELOCITY_ARROW_S``;
* ``/METHOD/plan/TAG/snapshot`` and ``.../snapshot_ellipse``: the accepted snapshot fixes the
  track starts and reacquires from, grey, with their 95 % ellipses, on the row of the track
  output they belong to (the first at or after them) and empty rows elsewhere, so they sit
  beside the track's own ellipse (the estimates', workbench/viewer/entities.py) at the
  same cursor;
* ``/METHOD/series/TAG/innovation/A-B`` (panel "track innovation (m)") and ``.../gate/A-B``
  (panel "track gate (sigma)": |innovation| / sigma), each with the rejected measurements
  as red points beside the line.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import rerun as rr

from workbench.viewer import blueprint as bp
from workbench.viewer.columns import Item, sender
from workbench.viewer.entities import ellipse_item, unwrap_seq
from workbench.viewer.trace import MethodTrace, sync_map

#: A velocity arrow is as long as the tag moves in this time, seconds.
VELOCITY_ARROW_S = 0.5


def _times(est: pd.DataFrame, rows: np.ndarray, tr: MethodTrace) -> bp.Times:
    """Return the timelines of estimate rows ``rows`` (as the entities of the fixes have them)."""
    t_ns = est["t_ns"].to_numpy(np.int64)[rows]
    seq = est["seq"].to_numpy(np.int64)[rows] if "seq" in est else np.full(len(rows), -1)
    sync = sync_map(tr.clock)
    frame = unwrap_seq(seq) if (seq >= 0).all() else np.arange(len(rows))
    return bp.Times(t_ns, None if sync is None else sync(t_ns), frame)


def _velocity_item(tr: MethodTrace, tag: str, rows: np.ndarray, rgb: tuple[int, int, int]
                   ) -> Item | None:
    est = tr.estimates
    xy = est[["x_m", "y_m"]].to_numpy(float)[rows]
    v = est[["vx_mps", "vy_mps"]].to_numpy(float)[rows]
    has = np.isfinite(xy).all(1) & np.isfinite(v).all(1)
    if not has.any():
        return None
    path = bp.plan_path(tr.method, tag, "velocity")
    cols = rr.Arrows2D.columns(origins=xy[has], vectors=v[has] * VELOCITY_ARROW_S)
    style = rr.Arrows2D.from_fields(colors=bp.color(rgb, 200), radii=0.012, draw_order=27.0)
    times = _times(est, rows, tr)

    def run(rec: rr.RecordingStream) -> None:
        rec.log(path, style, static=True)
        rec.send_columns(path, indexes=times.columns(),
                         columns=cols.partition(has.astype(np.int32)))

    return Item(path, None, run)


def snapshot_rows(est_t_ns: np.ndarray, snap_t_ns: np.ndarray) -> np.ndarray:
    """Return per track row (sorted ``est_t_ns`` (n,)) the snapshot fix it shows, -1 for none.

    A snapshot fix (times ``snap_t_ns`` (m,), sorted) belongs to the first track row at or
    after it (its own frame or sample when the track reports per frame); of several, the
    newest.
    """
    out = np.full(len(est_t_ns), -1, np.int64)
    at = np.searchsorted(est_t_ns, snap_t_ns, side="left")
    keep = at < len(est_t_ns)
    out[at[keep]] = np.flatnonzero(keep)  # later snapshots overwrite earlier ones
    return out


def _snapshot_items(tr: MethodTrace, tag: str, rows: np.ndarray) -> list[Item]:
    """Return the tag's snapshot fixes and their ellipses, one row per track row."""
    snap = tr.snapshots
    if snap is None or not len(snap):
        return []
    mine = snap[snap["tag"].astype(str).to_numpy() == tag].sort_values("t_ns", kind="stable")
    if not len(mine):
        return []
    est_t = tr.estimates["t_ns"].to_numpy(np.int64)[rows]
    which = snapshot_rows(est_t, mine["t_ns"].to_numpy(np.int64))
    has = which >= 0
    xy = np.full((len(rows), 2), np.nan)
    cov = np.full((len(rows), 3), np.nan)
    xy[has] = mine[["x_m", "y_m"]].to_numpy(float)[which[has]]
    cov[has] = mine[["cov_xx_m2", "cov_xy_m2", "cov_yy_m2"]].to_numpy(float)[which[has]]
    has &= np.isfinite(xy).all(axis=1)
    times = _times(tr.estimates, rows, tr)
    path = bp.plan_path(tr.method, tag, "snapshot")
    cols = [*rr.Points2D.columns(positions=xy[has]).partition(has.astype(np.int32))]
    style = rr.Points2D.from_fields(colors=bp.color(bp.SNAPSHOT_RGB, 200), radii=0.04,
                                    labels=[f"{tag} snapshot"], show_labels=False,
                                    draw_order=26.0)
    e_style = rr.Ellipses2D.from_fields(colors=bp.color(bp.SNAPSHOT_RGB, 180), line_radii=0.008,
                                        draw_order=19.0)
    ellipse = ellipse_item(bp.plan_path(tr.method, tag, "snapshot_ellipse"), times, xy, cov,
                           has, e_style)
    return [Item(path, None, sender(path, times, cols, style))] + ([ellipse] if ellipse else [])


def _series(path: str, panel: str, times: bp.Times, values: np.ndarray, rejected: np.ndarray,
            name: str, rgb: tuple[int, int, int]) -> list[Item]:
    """Return a line of ``values`` and red points where ``rejected``."""
    line_style = rr.SeriesLines(names=[name], colors=bp.color(rgb), widths=[1.0])
    point_path = f"{path}/rejected"
    point_style = rr.SeriesPoints(names=[f"{name} rejected"], colors=bp.color(bp.REJECTED_RGB),
                                  markers=["cross"], marker_sizes=[3.0])

    def line(rec: rr.RecordingStream) -> None:
        rec.log(path, line_style, static=True)
        rec.send_columns(path, indexes=times.columns(),
                         columns=rr.Scalars.columns(scalars=values))

    def points(rec: rr.RecordingStream) -> None:
        rec.log(point_path, point_style, static=True)
        rec.send_columns(point_path, indexes=times.take(rejected).columns(),
                         columns=rr.Scalars.columns(scalars=values[rejected]))

    items = [Item(path, panel, line)]
    if rejected.any():
        items.append(Item(point_path, panel, points))
    return items


def _innovation_items(tr: MethodTrace, tag: str, rows: np.ndarray, rgb: tuple[int, int, int]
                      ) -> list[Item]:
    meas = tr.tdoa
    if meas is None or "residual_m" not in meas or "sigma_m" not in meas:
        return []
    mine = meas[meas["fix"].isin(rows)]
    if not len(mine):
        return []
    pair = mine["anchor_a"].astype(str) + "-" + mine["anchor_b"].astype(str)
    items: list[Item] = []
    for name, sel in mine.groupby(pair.to_numpy(), sort=True).indices.items():
        m = mine.iloc[sel].sort_values("fix", kind="stable")
        y = m["residual_m"].to_numpy(float)
        ok = np.isfinite(y)
        if not ok.any():
            continue
        fix_rows = m["fix"].to_numpy(np.int64)[ok]
        times = _times(tr.estimates, fix_rows, tr)
        rejected = m["gated"].to_numpy(bool)[ok]
        gate = np.abs(y[ok]) / m["sigma_m"].to_numpy(float)[ok]
        label = f"{tr.method} {tag} {name}"
        items += _series(bp.series_path(tr.method, tag, f"innovation/{name}"),
                         bp.TRACK_INNOVATION, times, y[ok], rejected, label, rgb)
        items += _series(bp.series_path(tr.method, tag, f"gate/{name}"), bp.TRACK_GATE, times,
                         gate, rejected, label, rgb)
    return items


def track_items(tr: MethodTrace, k: int) -> list[Item]:
    """Return the track entities of the k-th method (none unless its estimates have velocity)."""
    est = tr.estimates
    if not {"vx_mps", "vy_mps"} <= set(est.columns):
        return []
    tags = est["tag"].astype(str).to_numpy()
    t_ns = est["t_ns"].to_numpy(np.int64)
    rgb_method = bp.METHOD_RGB[k % len(bp.METHOD_RGB)]
    items: list[Item] = []
    for j, tag in enumerate(sorted(set(tags))):
        rows = np.flatnonzero(tags == tag)
        rows = rows[np.argsort(t_ns[rows], kind="stable")]
        rgb = bp.shade(rgb_method, j)
        arrow = _velocity_item(tr, tag, rows, rgb)
        items += ([arrow] if arrow is not None else []) + _innovation_items(tr, tag, rows, rgb)
        items += _snapshot_items(tr, tag, rows)
    return items

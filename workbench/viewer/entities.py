"""The entities of a replay recording, built column-wise (docs/rerun.md, "Entities").

Every builder returns :class:`Item`s: an entity path, the panel it belongs to, and a
sender that puts all its rows out in one ``send_columns`` call. Per-fix entities get
exactly one row per fix (an empty row where there is nothing to draw), so the viewer
never shows a stale ellipse or hyperbola.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pandas as pd
import rerun as rr

from workbench.model.survey import Survey
from workbench.viewer import blueprint as bp
from workbench.viewer.columns import Item, scalar_item, sender, strip_column, text_column
from workbench.viewer.geometry import (
    Strips,
    ellipse_axes,
    hyperbola_branches,
    hyperbola_step,
    range_circles,
)
from workbench.viewer.series import clock_items
from workbench.viewer.trace import MethodTrace, SyncMap, sync_map

log = logging.getLogger(__name__)

UPDATE_RATE_WINDOW_NS = 1_000_000_000
_FLIP_Y = rr.Transform3D(scale=[1.0, -1.0, 1.0])


# --------------------------------------------------------------------------- columns


# --------------------------------------------------------------------------- timelines


def unwrap_seq(seq: np.ndarray, wrap: int = 256) -> np.ndarray:
    """Return the over-the-air sequence numbers (n,) unwrapped into a monotone count."""
    seq = np.asarray(seq, dtype=np.int64)
    if not len(seq):
        return seq
    return seq[0] + np.concatenate([[0], np.cumsum(np.diff(seq) % wrap)])


def update_rate_hz(t_ns: np.ndarray, window_ns: int = UPDATE_RATE_WINDOW_NS) -> np.ndarray:
    """Return per fix (sorted t_ns) the number of fixes in the trailing window, per second."""
    first = np.searchsorted(t_ns, t_ns - window_ns, side="right")
    return (np.arange(len(t_ns)) - first + 1) / (window_ns * 1e-9)


# --------------------------------------------------------------------------- per fix


@dataclass(frozen=True, slots=True)
class _Group:
    """The fixes of one tag under one method: rows ``rows`` of the estimates, in time order."""

    method: str
    tag: str
    rgb: tuple[int, int, int]
    rows: np.ndarray
    times: bp.Times
    xy_m: np.ndarray
    ok: np.ndarray
    status: np.ndarray


def _groups(tr: MethodTrace, rgb: tuple[int, int, int], sync: SyncMap | None) -> list[_Group]:
    """Return the estimates split by tag, each with its timelines."""
    est = tr.estimates
    t_ns = est["t_ns"].to_numpy(np.int64)
    tags = est["tag"].astype(str).to_numpy()
    status = est["status"].astype(str).to_numpy()
    xy = est[["x_m", "y_m"]].to_numpy(float)
    seq = est["seq"].to_numpy(np.int64) if "seq" in est else np.full(len(est), -1)
    sync_ns = sync(t_ns) if sync is not None else None
    out = []
    for k, tag in enumerate(sorted(set(tags))):
        rows = np.nonzero(tags == tag)[0]
        rows = rows[np.argsort(t_ns[rows], kind="stable")]
        frame = unwrap_seq(seq[rows]) if (seq[rows] >= 0).all() else np.arange(len(rows))
        times = bp.Times(t_ns[rows], None if sync_ns is None else sync_ns[rows], frame)
        ok = (status[rows] == "ok") & np.isfinite(xy[rows]).all(axis=1)
        out.append(_Group(tr.method, tag, bp.shade(rgb, k), rows, times, xy[rows], ok,
                          status[rows]))
    return out


def _marker_xy(g: _Group) -> tuple[np.ndarray, np.ndarray]:
    """Return (xy (n, 2), has (n,)): the fix position, else the tag's last accepted one."""
    finite = np.isfinite(g.xy_m).all(axis=1)
    last = np.maximum.accumulate(np.where(g.ok, np.arange(len(g.ok)), -1))
    xy = np.where(finite[:, None], g.xy_m, g.xy_m[np.maximum(last, 0)])
    return xy, finite | (last >= 0)


def _fix_item(g: _Group) -> Item:
    """Return the tag's current fix: its colour, or red with the reason when rejected."""
    xy, has = _marker_xy(g)
    ok = g.ok[has]
    colors = np.where(ok, bp.rgba(g.rgb), bp.rgba(bp.REJECTED_RGB)).astype(np.uint32)
    labels = np.where(ok, g.tag, np.char.add(f"{g.tag} rejected: ", g.status[has].astype(str)))
    path = bp.plan_path(g.method, g.tag, "fix")
    per_row = has.astype(np.int32)
    cols = [*rr.Points2D.columns(positions=xy[has], colors=colors).partition(per_row),
            text_column(rr.Points2D.descriptor_labels(), labels, per_row)]
    style = rr.Points2D.from_fields(radii=0.07, draw_order=30.0)
    return Item(path, None, sender(path, g.times, cols, style))


def _track_item(g: _Group) -> Item | None:
    """Return the track so far: a segment from each accepted fix to the next one."""
    idx = np.nonzero(g.ok)[0]
    if len(idx) < 2:
        return None
    seg = np.stack([g.xy_m[idx[:-1]], g.xy_m[idx[1:]]], axis=1)
    strips = Strips(seg.reshape(-1, 2), np.full(len(seg), 2), np.arange(len(seg)))
    path = bp.plan_path(g.method, g.tag, "track")
    style = rr.LineStrips2D.from_fields(colors=bp.color(g.rgb, 160), radii=0.015, draw_order=10.0)
    col = strip_column(strips, np.ones(len(seg), dtype=np.int32))
    return Item(path, None, sender(path, g.times.take(idx[1:]), [col], style), accumulate=True)


def _ellipse_item(g: _Group, est: pd.DataFrame) -> Item | None:
    """Return the 95 % covariance ellipse of each fix (empty where there is none)."""
    if not {"cov_xx_m2", "cov_xy_m2", "cov_yy_m2"} <= set(est.columns):
        return None
    c = est[["cov_xx_m2", "cov_xy_m2", "cov_yy_m2"]].to_numpy(float)[g.rows]
    style = rr.Ellipses2D.from_fields(colors=bp.color(g.rgb, 220), line_radii=0.012,
                                      draw_order=20.0)
    return ellipse_item(bp.plan_path(g.method, g.tag, "ellipse"), g.times, g.xy_m, c, g.ok,
                        style)


def ellipse_item(path: str, times: bp.Times, xy_m: np.ndarray, cov_m2: np.ndarray,
                 ok: np.ndarray, style: rr.Ellipses2D) -> Item | None:
    """Return the 95 % covariance ellipses of rows ``ok`` (the others get empty rows).

    ``xy_m`` (n, 2) the centres; ``cov_m2`` (n, 3) cov_xx, cov_xy, cov_yy; ``times`` the n
    rows' timelines. Ellipses2D has no rotation, so the entity carries a Transform3D per
    ellipse (translation to the centre, rotation about z onto the major axis) and the
    ellipse sits at its origin. None where no row has one.
    """
    c = cov_m2
    has = ok & np.isfinite(c).all(axis=1) & np.isfinite(xy_m).all(axis=1)
    if not has.any():
        return None
    cov = np.stack([c[has, 0], c[has, 1], c[has, 1], c[has, 2]], axis=-1).reshape(-1, 2, 2)
    half, angle = ellipse_axes(cov)
    n = len(angle)
    pose = rr.Transform3D.columns(
        translation=np.column_stack([xy_m[has], np.zeros(n)]),
        quaternion=np.column_stack([np.zeros((n, 2)), np.sin(angle / 2), np.cos(angle / 2)]))
    shape = rr.Ellipses2D.columns(half_sizes=half).partition(has.astype(np.int32))

    def run(rec: rr.RecordingStream) -> None:
        rec.log(path, style, static=True)
        rec.send_columns(path, indexes=times.take(has).columns(), columns=pose)
        rec.send_columns(path, indexes=times.columns(), columns=shape)

    return Item(path, None, run)


def _truth_items(g: _Group, est: pd.DataFrame) -> list[Item]:
    """Return the tag's truth at each fix and the error vector truth -> estimate."""
    if not {"truth_x_m", "truth_y_m"} <= set(est.columns):
        return []
    truth = est[["truth_x_m", "truth_y_m"]].to_numpy(float)[g.rows]
    has = np.isfinite(truth).all(axis=1)
    if not has.any():
        return []
    t_path = bp.plan_path(g.method, g.tag, "truth")
    t_style = rr.Points2D.from_fields(colors=bp.color(bp.TRUTH_RGB), radii=0.05, draw_order=25.0)
    t_cols = rr.Points2D.columns(positions=truth[has]).partition(has.astype(np.int32))
    both = has & g.ok
    e_path = bp.plan_path(g.method, g.tag, "error")
    e_style = rr.Arrows2D.from_fields(colors=bp.color(bp.ERROR_RGB, 230), radii=0.01,
                                      draw_order=28.0)
    e_cols = rr.Arrows2D.columns(origins=truth[both], vectors=g.xy_m[both] - truth[both])
    return [Item(t_path, None, sender(t_path, g.times, t_cols, t_style)),
            Item(e_path, None, sender(e_path, g.times, e_cols.partition(both.astype(np.int32)),
                                     e_style))]


def _rejection_item(g: _Group) -> Item | None:
    """Return a text line per rejected fix: which frame, and why."""
    bad = ~g.ok
    if not bad.any():
        return None
    frames = g.times.frame[bad] if g.times.frame is not None else np.nonzero(bad)[0]
    text = [f"{g.method} {g.tag} frame {f}: {s}" for f, s in zip(frames.tolist(), g.status[bad])]
    path = bp.rejections_path(g.method, g.tag)
    cols = rr.TextLog.columns(text=text, level=["WARN"] * len(text))
    return Item(path, bp.REJECTIONS, sender(path, g.times.take(bad), cols))


def _fix_series(g: _Group, est: pd.DataFrame) -> list[Item]:
    """Return the per-fix series: error vs truth, solver residual, anchors used, update rate."""
    name = f"{g.method} {g.tag}"
    items: list[Item | None] = []
    for col, panel in (("err_m", bp.ERROR), ("residual_rms_m", bp.RESIDUAL),
                       ("n_anchors", bp.ANCHORS_USED)):
        if col in est:
            v = est[col].to_numpy(float)[g.rows]
            items.append(scalar_item(bp.series_path(g.method, g.tag, col), panel, g.times, v,
                                      [name], [g.rgb]))
    ok_times = g.times.take(g.ok)
    items.append(scalar_item(bp.series_path(g.method, g.tag, "update_rate_hz"), bp.RATE,
                              ok_times, update_rate_hz(ok_times.t_ns), [name], [g.rgb]))
    return [i for i in items if i is not None]


# --------------------------------------------------------------------------- measurements


def _node_index(survey: Survey, ids: pd.Series) -> np.ndarray:
    """Return per row the index in ``survey.nodes`` of the node ``ids`` names (-1: unknown)."""
    where = {n.id: i for i, n in enumerate(survey.nodes)}
    cat = ids if isinstance(ids.dtype, pd.CategoricalDtype) else ids.astype(str).astype("category")
    lut = np.array([where.get(str(c), -1) for c in cat.cat.categories] + [-1], dtype=np.int64)
    return lut[cat.cat.codes.to_numpy()]


def _measure_strips(m: pd.DataFrame, plane_z_m: np.ndarray,
                    survey: Survey) -> tuple[Strips, np.ndarray, np.ndarray]:
    """Return (strips, label per strip, row of ``m`` per strip) of TDoA or range rows."""
    pos = survey.positions([n.id for n in survey.nodes])
    ids = np.array([n.id for n in survey.nodes] + [""], dtype=object)
    if survey.dimensions == 2:
        pos[:, 2] = 0.0
    lo, hi = survey.bounds_m(1.0)
    r_max_m = 1.5 * float(np.hypot(*(hi - lo)[:2]))  # well past the room in every direction
    if "ddiff_m" in m:
        ia, ib = _node_index(survey, m["anchor_a"]), _node_index(survey, m["anchor_b"])
        keep = np.nonzero((ia >= 0) & (ib >= 0))[0]
        strips = hyperbola_branches(pos[ia[keep]], pos[ib[keep]],
                                    m["ddiff_m"].to_numpy(float)[keep], plane_z_m[keep], r_max_m)
        label = ids[ia[keep]] + "/" + ids[ib[keep]]
    else:
        ia = _node_index(survey, m["anchor"])
        keep = np.nonzero(ia >= 0)[0]
        strips = range_circles(pos[ia[keep]], m["range_m"].to_numpy(float)[keep], plane_z_m[keep])
        label = ids[ia[keep]]
    if len(keep) < len(m):
        log.warning("%d measurements name anchors that are not in the survey", len(m) - len(keep))
    return strips, label[strips.owner], keep[strips.owner]


def _plane_z(est: pd.DataFrame, survey: Survey) -> np.ndarray:
    """Return per fix the floor-plan cut's height: 0 in 2-D, the fix's z (else anchors' mean)."""
    if survey.dimensions == 2 or "z_m" not in est:
        return np.zeros(len(est))
    z = est["z_m"].to_numpy(float)
    return np.where(np.isfinite(z), z, float(survey.positions(survey.anchors)[:, 2].mean()))


def _chosen_measurements(meas: pd.DataFrame, groups: list[_Group], n_est: int,
                         step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (rows of ``meas`` of every step-th fix per tag, their fix's group, its position).

    Rows come ordered by group, then by the fix's position in its group.
    """
    group_of, pos_of = np.full(n_est + 1, -1), np.full(n_est + 1, -1)
    for gi, g in enumerate(groups):
        group_of[g.rows], pos_of[g.rows] = gi, np.arange(len(g.rows))
    fix = meas["fix"].to_numpy(np.int64)
    fix = np.where((fix >= 0) & (fix < n_est), fix, n_est)
    chosen = np.nonzero((group_of[fix] >= 0) & (pos_of[fix] % step == 0))[0]
    chosen = chosen[np.lexsort((pos_of[fix[chosen]], group_of[fix[chosen]]))]
    return chosen, group_of[fix[chosen]], pos_of[fix[chosen]]


def _geometry_items(tr: MethodTrace, groups: list[_Group], survey: Survey,
                    step: int) -> list[Item]:
    """Return per tag each fix's hyperbolae (TDoA) or range circles (TWR), every step-th fix.

    Computed once for the whole method, then split by tag; the fixes in between get
    empty rows, so the viewer never shows the curves of an older fix.
    """
    meas = tr.tdoa if tr.tdoa is not None and len(tr.tdoa) else tr.ranges
    if meas is None or not len(meas):
        return []
    chosen, group, pos = _chosen_measurements(meas, groups, len(tr.estimates), step)
    plane_z = _plane_z(tr.estimates, survey)[meas["fix"].to_numpy(np.int64)[chosen]]
    strips, labels, row = _measure_strips(meas.iloc[chosen], plane_z, survey)
    gated = np.zeros(len(row), dtype=bool)
    if "gated" in meas:
        gated = meas["gated"].to_numpy(bool)[chosen[row]]
    labels = np.where(gated, labels + " gated", labels)
    bounds = np.searchsorted(group[row], np.arange(len(groups) + 1))
    point_at = np.concatenate([[0], np.cumsum(strips.lengths)])
    what = "hyperbolae" if "ddiff_m" in meas else "ranges"
    items = []
    for gi, g in enumerate(groups):
        s0, s1 = bounds[gi], bounds[gi + 1]
        sub = Strips(strips.points[point_at[s0]:point_at[s1]], strips.lengths[s0:s1],
                     strips.owner[s0:s1])
        per_row = np.bincount(pos[row[s0:s1]], minlength=len(g.rows)).astype(np.int32)
        rgba = np.where(gated[s0:s1], bp.rgba(bp.REJECTED_RGB, 150), bp.rgba(g.rgb, 110))
        cols = [strip_column(sub, per_row),
                text_column(rr.LineStrips2D.descriptor_labels(), labels[s0:s1], per_row),
                rr.ComponentColumn(rr.LineStrips2D.descriptor_colors(),
                                   rr.components.ColorBatch(rgba.astype(np.uint32)),
                                   lengths=per_row)]
        path = bp.plan_path(g.method, g.tag, what)
        style = rr.LineStrips2D.from_fields(radii=0.01, draw_order=5.0)
        items.append(Item(path, None, sender(path, g.times, cols, style)))
    return items


# --------------------------------------------------------------------------- series


# --------------------------------------------------------------------------- the whole


def survey_items(survey: Survey) -> list[Item]:
    """Return the static survey: anchors and sync nodes with labels, and the room bounds."""

    def run(rec: rr.RecordingStream) -> None:
        rec.log(bp.SURVEY, _FLIP_Y, static=True)
        for what, ids, rgb in (("anchors", survey.anchors, bp.SURVEY_RGB),
                               ("sync", survey.sync_nodes, bp.SYNC_RGB)):
            if not ids:
                continue
            pos = survey.positions(ids)
            labels = ids if survey.dimensions == 2 else [f"{i} z={p[2]:.2f} m"
                                                         for i, p in zip(ids, pos)]
            rec.log(f"{bp.SURVEY}/{what}", rr.Points2D(pos[:, :2], labels=labels,
                                                      colors=bp.color(rgb), radii=0.1,
                                                      draw_order=40.0), static=True)
        lo, hi = survey.bounds_m(1.0)
        box = [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [lo[0], lo[1]]]
        rec.log(f"{bp.SURVEY}/bounds", rr.LineStrips2D([box], colors=bp.color((120, 120, 120)),
                                                       radii=0.01, draw_order=1.0), static=True)

    return [Item(bp.SURVEY, bp.FLOOR, run)]


def method_items(tr: MethodTrace, k: int, survey: Survey,
                 thin_max: int | None) -> tuple[list[Item], int]:
    """Return every entity of the k-th method and its hyperbola thinning step."""
    root = bp.plan_root(tr.method)
    groups = _groups(tr, bp.METHOD_RGB[k % len(bp.METHOD_RGB)], sync_map(tr.clock))
    step = max([hyperbola_step(len(g.rows), thin_max) for g in groups], default=1)
    items: list[Item | None] = [Item(root, bp.FLOOR, lambda rec: rec.log(root, _FLIP_Y,
                                                                         static=True))]
    items += _geometry_items(tr, groups, survey, step)
    for g in groups:
        items += [_fix_item(g), _track_item(g), _ellipse_item(g, tr.estimates),
                  *_truth_items(g, tr.estimates), _rejection_item(g),
                  *_fix_series(g, tr.estimates)]
    items += clock_items(tr, k)
    return [i for i in items if i is not None], step

"""Fixes along a track with history: the paper's two-anchor mode (2-D with two ranges).

With only ``dims`` ranges (two circles in 2-D, three spheres in 3-D) the cost has
two minima, mirror images across the anchors' line (plane). The paper solves it
with bound constraints and history: the solver starts from the last fix and is
kept inside a box (the survey's infrastructure box, or a configured one); of the
solution and its mirror image, the one inside the box wins, and when both are
inside, the one nearer the last fix. Without any history (no earlier fix and no
configured start) a fix with both images inside the box is "ambiguous_mirror".

History cannot follow a tag that crosses the anchors' line: it stays on the
side it was last seen on until a fix with dims + 1 ranges puts it right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.model.errors import GeometryError
from workbench.solvers.fixes import STATUS_DTYPE, FixStatus
from workbench.solvers.twr import (
    AMBIGUOUS_MIRROR,
    OUT_OF_BOUNDS,
    Bounds,
    FixBatch,
    Problem,
    Solver,
    check_bounds,
    finish,
    prepare,
    solve_batched,
    solve_closed_form,
    solve_one,
)

#: Mirror images closer than this are one point (the tag sits on the anchors' line).
_SAME_POINT_M = 1e-6


@dataclass(frozen=True, slots=True)
class HistoryConfig:
    """How a track is solved: the solver, the box and an optional prior start (3,) in metres."""

    solver: Solver = Solver.POWELL
    bounds_m: Bounds | None = None
    start_m: np.ndarray | None = None


def mirror_point_m(p_m: np.ndarray, anchors_m: np.ndarray) -> np.ndarray:
    """Return the mirror image(s) of p ((d,) or (n, d)) across the affine hull of anchors (k, d)."""
    base = anchors_m[0]
    span = (anchors_m[1:] - base).T
    v = np.atleast_2d(p_m) - base
    coef, *_ = np.linalg.lstsq(span, v.T, rcond=None)
    out = base + 2.0 * (span @ coef).T - v
    return out if np.ndim(p_m) == 2 else out[0]


def _inside(p: np.ndarray, bnd: Bounds | None) -> bool:
    return bnd is None or bool(((p >= bnd[0] - 1e-9) & (p <= bnd[1] + 1e-9)).all())


def resolve_mirror(
    p_m: np.ndarray, anchors_m: np.ndarray, last_m: np.ndarray | None, bnd: Bounds | None
) -> tuple[np.ndarray, str]:
    """Return (the chosen image (d,), status) of a fix from exactly dims anchors (k, d)."""
    twin = mirror_point_m(p_m, anchors_m)
    if np.linalg.norm(twin - p_m) < _SAME_POINT_M:
        return p_m, FixStatus.OK.value
    cands = [c for c in (p_m, twin) if _inside(c, bnd)]
    if not cands:
        return p_m, OUT_OF_BOUNDS
    if len(cands) == 1:
        return cands[0], FixStatus.OK.value
    if last_m is None:
        return p_m, AMBIGUOUS_MIRROR
    near = min(cands, key=lambda c: float(np.linalg.norm(c - last_m)))
    return near, FixStatus.OK.value


def _first_start(cfg: HistoryConfig, dims: int) -> np.ndarray | None:
    if cfg.start_m is None:
        return None
    start = np.asarray(cfg.start_m, dtype=np.float64)[:dims]
    if start.shape != (dims,) or not np.isfinite(start).all():
        raise GeometryError(f"start_m {cfg.start_m!r} must be {dims} or 3 finite numbers")
    return start


def _lift(pb: Problem, rows: np.ndarray, cols: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
    """Return anchors (k, 3) and ranges (r, k) of a sub-problem, in the solvers' input shapes."""
    anchors3 = np.zeros((len(pb.anchors), 3))
    anchors3[:, : pb.dims] = pb.anchors
    ranges = np.where(pb.mask, pb.ranges, np.nan)
    return anchors3[cols], ranges[np.ix_(rows, np.arange(len(pb.anchors))[cols])]


def _vector_rows(pb: Problem, rows: np.ndarray, solver: Solver, bnd: Bounds | None) -> FixBatch:
    anchors3, ranges = _lift(pb, np.flatnonzero(rows), slice(None))
    sig = pb.sigma[rows]
    if solver is Solver.CLOSED:
        return solve_closed_form(anchors3, ranges, dims=pb.dims, sigma_m=sig)
    return solve_batched(anchors3, ranges, dims=pb.dims, sigma_m=sig, bounds_m=bnd)


def _off_hull(x0: np.ndarray, anchors: np.ndarray, bnd: Bounds | None) -> np.ndarray:
    """Return starts x0 ((d,) or (n, d)), each moved 0.1 m off the anchors' line if on it.

    On the line the range Jacobian has no component across it, so a gradient solver
    would never leave it; the side it steps to does not matter, the mirror test decides.
    """
    pts = np.atleast_2d(x0).astype(np.float64)
    on = np.linalg.norm(mirror_point_m(pts, anchors) - pts, axis=1) <= 1e-3
    if on.any():
        normal = np.linalg.svd(anchors[1:] - anchors[0])[2][-1]
        out = pts + 0.1 * normal
        if bnd is not None:
            flip = ~((out >= bnd[0]) & (out <= bnd[1])).all(axis=1)
            out[flip] = pts[flip] - 0.1 * normal
        pts[on] = out[on]
    return pts if np.ndim(x0) == 2 else pts[0]


def _batched_two_anchor(pb: Problem, rows: np.ndarray, x0: np.ndarray,
                        bnd: Bounds | None) -> tuple[np.ndarray, np.ndarray]:
    """Return (positions (r, d), converged (r,)) of two-anchor rows in one call per anchor pair."""
    pos = np.full((len(rows), pb.dims), np.nan)
    conv = np.zeros(len(rows), dtype=bool)
    pairs = pb.mask[rows]
    for pattern in np.unique(pairs, axis=0):
        sel = np.flatnonzero((pairs == pattern).all(axis=1))
        start = _off_hull(x0[sel], pb.anchors[pattern], bnd)
        anchors3, ranges = _lift(pb, rows[sel], slice(None))
        x03 = np.zeros((len(sel), 3))
        x03[:, : pb.dims] = start
        fb = solve_batched(anchors3, ranges, dims=pb.dims, sigma_m=pb.sigma[rows[sel]],
                           x0_m=x03, bounds_m=bnd, min_meas=pb.dims)
        pos[sel], conv[sel] = fb.xyz_m[:, : pb.dims], fb.ok
    return pos, conv


def _previous_full(full_ok: np.ndarray, p: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Return per row the last ok full fix before it (n, d), ``fallback`` where none is."""
    idx = np.where(full_ok, np.arange(len(full_ok)), -1)
    last = np.maximum.accumulate(idx)
    before = np.concatenate([[-1], last[:-1]])
    return np.where((before >= 0)[:, None], p[np.maximum(before, 0)], fallback)


@dataclass(frozen=True, slots=True)
class History:
    """What a track's next fixes start from: the last ok fix (d,), and the last ok fix with
    dims + 1 ranges (d,) (the batched solver's two-anchor start), each None before one."""

    last_m: np.ndarray | None = None
    last_full_m: np.ndarray | None = None

    @classmethod
    def start(cls, cfg: HistoryConfig, dims: int) -> History:
        """Return the history before a track's first row: the configured start, if any."""
        return cls(_first_start(cfg, dims))


def solve_with_history(
    anchors_m: np.ndarray,
    ranges_m: np.ndarray,
    cfg: HistoryConfig,
    *,
    dims: int = 2,
    sigma_m: float | np.ndarray = 0.05,
) -> FixBatch:
    """Return fixes of rows in time order (n, K), each started from the last good fix.

    Rows with dims + 1 or more ranges are ordinary fixes; rows with exactly dims ranges
    are two-anchor fixes resolved by the box and history; fewer is "too_few_measurements".
    The closed form takes no two-anchor rows. The scipy solvers go row by row from the
    last fix (the paper's history); the closed form and the batched solver solve the full
    rows in one call, and the batched solver the two-anchor rows in one call per anchor
    pair, started from the last full fix; the mirror choice is sequential for all.
    """
    return solve_carried(anchors_m, ranges_m, cfg, History.start(cfg, dims), dims=dims,
                         sigma_m=sigma_m)[0]


def solve_carried(
    anchors_m: np.ndarray,
    ranges_m: np.ndarray,
    cfg: HistoryConfig,
    history: History,
    *,
    dims: int = 2,
    sigma_m: float | np.ndarray = 0.05,
) -> tuple[FixBatch, History]:
    """Return (:func:`solve_with_history`'s fixes of these rows started from ``history``,
    the history after them): a track solved in pieces, each piece's history handed to the
    next, gives the fixes of one call."""
    pb = prepare(anchors_m, ranges_m, dims=dims, sigma_m=sigma_m)
    solver = Solver(cfg.solver)
    bnd = check_bounds(cfg.bounds_m, dims)
    first = _first_start(cfg, dims)
    last = history.last_m
    n_meas = pb.mask.sum(axis=1)
    p = np.full((len(n_meas), dims), np.nan)
    status = np.full(len(n_meas), FixStatus.TOO_FEW_MEASUREMENTS.value, dtype=STATUS_DTYPE)
    full, two = n_meas >= dims + 1, n_meas == dims
    vector = solver in (Solver.CLOSED, Solver.BATCHED)
    if vector and full.any():
        fb = _vector_rows(pb, full, solver, bnd)
        p[full], status[full] = fb.xyz_m[:, :dims], fb.status
    if solver is Solver.CLOSED:
        two[:] = False
    full_ok = full & (status == FixStatus.OK.value)
    last_full = history.last_full_m
    raw, conv = np.full_like(p, np.nan), np.zeros(len(p), dtype=bool)
    if solver is Solver.BATCHED and two.any():
        fallback = last_full if last_full is not None else _default_start(first, bnd, pb)
        x0 = _previous_full(full_ok, p, fallback)
        raw[two], conv[two] = _batched_two_anchor(pb, np.flatnonzero(two), x0[two], bnd)
    if full_ok.any():
        last_full = p[np.flatnonzero(full_ok)[-1]].copy()
    for i in np.flatnonzero(full | two):
        m = pb.mask[i]
        if full[i] and not vector:
            x0 = last if last is not None else pb.anchors[m].mean(0)
            x, ok = solve_one(solver, pb.anchors[m], pb.ranges[i, m], pb.sigma[i, m], x0, bnd)
            p[i], status[i] = x, FixStatus.OK.value if ok else FixStatus.NO_CONVERGENCE.value
        elif two[i]:
            if solver is Solver.BATCHED:
                x, ok = raw[i], bool(conv[i])
            else:
                x0 = _off_hull(last if last is not None else _default_start(None, bnd, pb),
                               pb.anchors[m], bnd)
                x, ok = solve_one(solver, pb.anchors[m], pb.ranges[i, m], pb.sigma[i, m], x0, bnd)
            st = FixStatus.NO_CONVERGENCE.value
            if ok:
                x, st = resolve_mirror(x, pb.anchors[m], last, bnd)
            p[i], status[i] = x, st
            if ok and np.linalg.norm(mirror_point_m(x, pb.anchors[m]) - x) < _SAME_POINT_M:
                continue  # a fix on the anchors' line tells no side: keep the history
        if status[i] == FixStatus.OK.value:
            last = p[i]
    return finish(pb, p, status), History(None if last is None else last.copy(), last_full)


def _default_start(last: np.ndarray | None, bnd: Bounds | None, pb: Problem) -> np.ndarray:
    """Return the start without history: the prior, the box centre, or the anchors' centroid."""
    if last is not None:
        return last
    if bnd is not None:
        return (bnd[0] + bnd[1]) / 2.0
    return pb.anchors.mean(axis=0)

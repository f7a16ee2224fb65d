"""Which propagation paths cross an obstacle: segment versus box, segment versus prism.

Vectorized over many segments; pure numpy.
"""

from __future__ import annotations

import numpy as np

from workbench.sim.radio_config import NlosRegion


def _slab_interval(
    p0: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return (t_enter, t_exit) of the lines p0 + t d (m, k) inside the slabs [lo, hi] (k,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - p0) / d
        t2 = (hi - p0) / d
    parallel = d == 0
    inside = (p0 >= lo) & (p0 <= hi)
    t_lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    t_hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return t_lo.max(axis=1), t_hi.min(axis=1)


def crosses_box(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Return whether each segment p0 -> p1 (m, 3) touches the box [lo, hi] (3,); shape (m,)."""
    t_in, t_out = _slab_interval(p0, p1 - p0, lo, hi)
    return (t_in <= t_out) & (t_out >= 0.0) & (t_in <= 1.0)


def _inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Return whether points (m, 2) lie inside the polygon (k, 2) (even-odd rule)."""
    x, y = pts[:, :1], pts[:, 1:2]
    a, b = poly, np.roll(poly, -1, axis=0)
    straddle = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.count_nonzero(straddle & (x < x_cross), axis=1) % 2) == 1


def _segments_cross_edges(q0: np.ndarray, q1: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Return whether 2-D segments q0 -> q1 (m, 2) cross any polygon edge; shape (m,)."""
    a, b = poly[None, :, :], np.roll(poly, -1, axis=0)[None, :, :]
    p, r = q0[:, None, :], (q1 - q0)[:, None, :]
    s = b - a
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    hit = (denom != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return hit.any(axis=1)


def crosses_prism(
    p0: np.ndarray, p1: np.ndarray, poly: np.ndarray, z_lo: float, z_hi: float
) -> np.ndarray:
    """Return whether segments (m, 3) touch the polygon (k, 2) extruded over [z_lo, z_hi]."""
    d = p1 - p0
    t_in, t_out = _slab_interval(p0[:, 2:], d[:, 2:], np.array([z_lo]), np.array([z_hi]))
    t_in, t_out = np.maximum(t_in, 0.0), np.minimum(t_out, 1.0)
    in_z = t_in <= t_out
    t_in, t_out = np.where(in_z, t_in, 0.0), np.where(in_z, t_out, 0.0)
    q0 = (p0 + t_in[:, None] * d)[:, :2]
    q1 = (p0 + t_out[:, None] * d)[:, :2]
    hit = (
        _inside_polygon(q0, poly) | _inside_polygon(q1, poly) | _segments_cross_edges(q0, q1, poly)
    )
    return in_z & hit


def crossings(p0: np.ndarray, p1: np.ndarray, regions: tuple[NlosRegion, ...]) -> np.ndarray:
    """Return a (m, n_regions) mask: segment p0 -> p1 (m, 3) crosses region j."""
    out = np.zeros((len(p0), len(regions)), dtype=bool)
    for j, reg in enumerate(regions):
        lo, hi = np.array(reg.lo_m), np.array(reg.hi_m)
        box = crosses_box(p0, p1, lo, hi)
        if reg.polygon_m:
            sel = np.flatnonzero(box)  # the bounding box is a cheap first filter
            box[sel] = crosses_prism(p0[sel], p1[sel], np.array(reg.polygon_m), lo[2], hi[2])
        out[:, j] = box
    return out

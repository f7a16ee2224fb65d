"""Floor-plan geometry of the Rerun output, pure numpy: ellipses, hyperbola branches, circles.

A TDoA measurement ``ddiff_m = |p - b| - |p - a|`` is one branch of a hyperbola with foci
at anchors a and b; :func:`hyperbola_branches` samples it (or, in 3-D, its cut by the
horizontal plane of the fix). Strips come out flat (points, lengths, owner), ready to be
one arrow list array.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: 95 % quantile of chi-square with 2 degrees of freedom: exactly -2 ln(0.05) = 5.991.
CHI2_95_2DOF = -2.0 * math.log(0.05)
#: Samples along one 2-D hyperbola branch.
BRANCH_SAMPLES = 41
#: Rays around the anchor for a 3-D cut (a closed curve needs the full circle): 6 degrees apart.
SLICE_RAYS = 60
#: Points of a closed range circle.
CIRCLE_POINTS = 65
#: Pairs per block: keeps the (pairs x samples) temporaries in cache.
_BLOCK = 2048


def ellipse_axes(cov_m2: np.ndarray, chi2: float = CHI2_95_2DOF) -> tuple[np.ndarray, np.ndarray]:
    """Return (half_sizes (n, 2) m, angle_rad (n,)) of the ``chi2`` confidence ellipses.

    cov_m2 : (n, 2, 2) m^2, symmetric positive semi-definite. Its eigen-decomposition in
    closed form: eigenvalues (a + c) / 2 +- sqrt(((a - c) / 2)^2 + b^2), the major
    eigenvector at angle atan2(2 b, a - c) / 2 (counter-clockwise from +x, in
    [-pi/2, pi/2]). half_sizes = sqrt(chi2 * eigenvalue), major first, so every point p
    of the outline satisfies (p - c)^T cov^-1 (p - c) = chi2.
    """
    a, b, c = cov_m2[:, 0, 0], cov_m2[:, 0, 1], cov_m2[:, 1, 1]
    mean, spread = (a + c) / 2.0, np.hypot((a - c) / 2.0, b)
    lam = np.column_stack([mean + spread, mean - spread])
    half = np.sqrt(chi2 * np.clip(lam, 0.0, None))
    return half, 0.5 * np.arctan2(2.0 * b, a - c)


@dataclass(frozen=True, slots=True)
class Strips:
    """Line strips in flat form: points (k, 2), strip lengths (s,), owner row of each strip (s,)."""

    points: np.ndarray
    lengths: np.ndarray
    owner: np.ndarray


def _runs(valid: np.ndarray, points: np.ndarray) -> Strips:
    """Return the runs of >= 2 consecutive valid samples of each row as strips.

    valid : (m, S) bool; points : (m, S, 2).
    """
    m, s = valid.shape
    padded = np.zeros((m, s + 2), dtype=np.int8)
    padded[:, 1:-1] = valid
    edges = np.diff(padded, axis=1)
    start_r, start_c = np.nonzero(edges == 1)
    _, end_c = np.nonzero(edges == -1)
    lengths = end_c - start_c
    keep = lengths >= 2
    start_r, start_c, lengths = start_r[keep], start_c[keep], lengths[keep]
    out_start = np.cumsum(lengths) - lengths
    flat = np.repeat(start_r * s + start_c - out_start, lengths) + np.arange(int(lengths.sum()))
    return Strips(points.reshape(-1, 2)[flat], lengths, start_r)


def hyperbola_branches(a_m: np.ndarray, b_m: np.ndarray, ddiff_m: np.ndarray,
                       plane_z_m: np.ndarray, r_max_m: float,
                       n_samples: int = BRANCH_SAMPLES) -> Strips:
    """Return the branches {p : |p - b| - |p - a| = d} cut by the planes z = plane_z_m, as strips.

    a_m, b_m : (m, 3) anchor positions, m; ddiff_m, plane_z_m : (m,). Points are found
    along rays from a's foot point in the plane (inside the branch, so the samples
    crowd where the curve bends), out to r_max_m. Where the plane holds both anchors
    (2-D) the branch has the closed polar form of :func:`_planar_branches`; otherwise
    each ray solves (K + 2 r s)^2 = 4 d^2 (r^2 + h^2) for r (the general slice).
    """
    h = plane_z_m - a_m[:, 2]
    hb = plane_z_m - b_m[:, 2]
    planar = bool(((np.abs(h) < 1e-9) & (np.abs(hb) < 1e-9)).all())
    parts = []
    for i in range(0, len(ddiff_m), _BLOCK):
        blk = slice(i, i + _BLOCK)
        if planar:
            part = _planar_branches(a_m[blk, :2], b_m[blk, :2], ddiff_m[blk], r_max_m, n_samples)
        else:
            part = _sliced_branches(a_m[blk, :2], b_m[blk, :2], h[blk], hb[blk], ddiff_m[blk],
                                    r_max_m, SLICE_RAYS)
        parts.append(Strips(part.points, part.lengths, part.owner + i))
    return _concat(parts)


def _concat(parts: list[Strips]) -> Strips:
    """Return the strips of ``parts`` one after another."""
    if not parts:
        return Strips(np.zeros((0, 2)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    return Strips(*(np.concatenate([getattr(p, f) for p in parts])
                    for f in ("points", "lengths", "owner")))


def _planar_branches(a2: np.ndarray, b2: np.ndarray, d: np.ndarray, r_max_m: float,
                     n_samples: int) -> Strips:
    """Return the 2-D branches, each sampled over its arc of rays that stay within r_max_m.

    With L = |a - b| and psi the ray's angle from the direction a -> b, the branch is
    r(psi) = (L^2 - d^2) / (2 (d + L cos psi)) (a focus-centred conic); r <= r_max holds
    for cos psi >= ((L^2 - d^2) / (2 r_max) - d) / L. No branch exists when |d| >= L.
    """
    ab = b2 - a2
    length = np.hypot(ab[:, 0], ab[:, 1])
    exists = np.abs(d) < length
    a2, ab, length, d = a2[exists], ab[exists], length[exists], d[exists]
    k = length**2 - d**2
    cos_min = np.clip((k / (2.0 * r_max_m) - d) / length, -1.0, 1.0)
    psi = np.arccos(cos_min)[:, None] * np.linspace(-1.0, 1.0, n_samples)[None, :]
    cos_psi, sin_psi = np.cos(psi), np.sin(psi)
    r = k[:, None] / (2.0 * (d[:, None] + length[:, None] * cos_psi))
    ex, ey = (ab / length[:, None]).T[:, :, None]
    pts = np.empty(psi.shape + (2,))
    pts[..., 0] = a2[:, 0, None] + r * (ex * cos_psi - ey * sin_psi)
    pts[..., 1] = a2[:, 1, None] + r * (ey * cos_psi + ex * sin_psi)
    owner = np.nonzero(exists)[0]
    return Strips(pts.reshape(-1, 2), np.full(len(owner), n_samples), owner)


def _sliced_branches(a2: np.ndarray, b2: np.ndarray, h: np.ndarray, hb: np.ndarray,
                     d: np.ndarray, r_max_m: float, n_samples: int) -> Strips:
    """Return the cuts of 3-D branches by horizontal planes (h, hb: plane height above a, b).

    On the ray p = a' + r u: |p - a|^2 = r^2 + h^2 and |p - b|^2 = |w|^2 + 2 r s + r^2 + hb^2
    (w = a' - b', s = w . u), so |p - b| = |p - a| + d becomes K + 2 r s = 2 d |p - a| with
    K = |w|^2 + hb^2 - h^2 - d^2; squaring gives a quadratic in r. A root is kept when
    r > 0 and K + 2 r s has the sign of d (the unsquared equation), the nearest one per ray.
    """
    w = a2 - b2
    norm = np.hypot(w[:, 0], w[:, 1])[:, None]
    toward_b = np.where(norm > 1e-9, -w / np.maximum(norm, 1e-9), [1.0, 0.0])  # any axis if stacked
    ex, ey = toward_b.T[:, :, None]
    psi = np.linspace(-np.pi, np.pi, n_samples, endpoint=False) + np.pi / n_samples
    cos_psi, sin_psi = np.cos(psi)[None, :], np.sin(psi)[None, :]
    u = np.stack([ex * cos_psi - ey * sin_psi, ey * cos_psi + ex * sin_psi], axis=-1)
    s = w[:, None, 0] * u[..., 0] + w[:, None, 1] * u[..., 1]
    k = ((w**2).sum(axis=1) + hb**2 - h**2 - d**2)[:, None]
    dd = d[:, None]
    qa, qb, qc = 4.0 * (s**2 - dd**2), 4.0 * k * s, k**2 - 4.0 * dd**2 * h[:, None] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.clip(qb**2 - 4.0 * qa * qc, 0.0, None))
        q = -0.5 * (qb + np.where(qb >= 0, root, -root))
        best = np.full(s.shape, np.inf)
        for r in (q / qa, qc / q):
            ok = np.isfinite(r) & (r > 0) & (r <= r_max_m) & (dd * (k + 2.0 * r * s) >= 0)
            best = np.where(ok & (r < best), r, best)
    valid = np.isfinite(best)
    points = a2[:, None, :] + np.where(valid, best, 0.0)[..., None] * u
    return _runs(valid, points)


def range_circles(center_m: np.ndarray, range_m: np.ndarray, plane_z_m: np.ndarray,
                  n_points: int = CIRCLE_POINTS) -> Strips:
    """Return the circles where the spheres |p - center| = range cut the planes z = plane_z_m.

    center_m : (m, 3) m; range_m, plane_z_m : (m,). A sphere missing its plane gives no strip.
    """
    h = plane_z_m - center_m[:, 2]
    with np.errstate(invalid="ignore"):
        radius = np.sqrt(range_m**2 - h**2)
    ok = np.isfinite(radius)
    t = np.linspace(0.0, 2.0 * np.pi, n_points)
    unit = np.stack([np.cos(t), np.sin(t)], axis=-1)
    pts = center_m[ok, None, :2] + radius[ok, None, None] * unit[None]
    owner = np.nonzero(ok)[0]
    return Strips(pts.reshape(-1, 2), np.full(len(owner), n_points), owner)


def hyperbola_step(n_fixes: int, thin_max: int | None) -> int:
    """Return k: every k-th fix of a tag gets its hyperbolae (1 unless n_fixes > thin_max)."""
    if thin_max is None or n_fixes <= thin_max:
        return 1
    return math.ceil(n_fixes / thin_max)

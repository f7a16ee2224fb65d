"""TWR solvers on one cost: against seeded truth, against each other, and on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.model.errors import GeometryError
from workbench.solvers.twr import (
    Solver,
    solve,
    solve_batched,
    solve_closed_form,
    solve_iterative,
)

ROOM3 = np.array([[5.2, 4.3, 0.0], [0.0, 0.0, 0.0], [0.0, 4.3, 0.0]])
ROOM5 = np.vstack([ROOM3, [[5.2, 0.0, 0.0], [2.6, -0.5, 0.0]]])
CUBE6 = np.array([[0, 0, 0.2], [6, 0, 2.8], [6, 5, 0.3], [0, 5, 2.6], [3, 2.5, 3.0],
                  [3, -0.5, 1.0]])


def _points(rng: np.random.Generator, n: int, dims: int) -> np.ndarray:
    p = np.zeros((n, 3))
    p[:, 0] = rng.uniform(0.5, 4.7, n)
    p[:, 1] = rng.uniform(0.5, 3.8, n)
    if dims == 3:
        p[:, 2] = rng.uniform(0.5, 2.5, n)
    return p


def _assert_same_minimum(a: np.ndarray, b: np.ndarray, cov: np.ndarray, dims: int,
                         frac: float = 1e-4) -> None:
    """Assert two solutions of one cost differ by under ``frac`` of the fix's standard deviation.

    Near the minimum c* the cost (in sigma units) is c* + (dp / sd)^2. TRF, BFGS and the
    batched LM stop on steps or gradients of order 1e-8, so dp <~ 1e-4 sd. Powell stops
    when an iteration lowers the cost by less than ftol = 1e-4 of c* (c* ~ K - dims, at
    most 4 here), so (dp / sd)^2 <~ 4e-4: dp <~ 2e-2 sd.
    """
    sd = np.sqrt(np.trace(cov[:, :dims, :dims], axis1=1, axis2=2))
    dp = np.linalg.norm(a[:, :dims] - b[:, :dims], axis=1)
    assert (dp <= frac * sd).all(), (dp / sd).max()


def _ranges(anchors: np.ndarray, p: np.ndarray, dims: int) -> np.ndarray:
    return np.linalg.norm(p[:, None, :dims] - anchors[None, :, :dims], axis=2)


@pytest.mark.parametrize(("anchors", "dims"), [(ROOM3, 2), (ROOM5, 2), (CUBE6[:4], 3), (CUBE6, 3)])
def test_zero_noise_closed_form_equals_least_squares_equals_truth(
    anchors: np.ndarray, dims: int
) -> None:
    rng = np.random.default_rng(1)
    p = _points(rng, 50, dims)
    r = _ranges(anchors, p, dims)
    closed = solve_closed_form(anchors, r, dims=dims)
    lsq = solve_iterative(anchors, r, solver="trf", dims=dims)
    assert closed.ok.all() and lsq.ok.all()
    np.testing.assert_allclose(closed.xyz_m[:, :dims], p[:, :dims], atol=1e-9)
    np.testing.assert_allclose(lsq.xyz_m[:, :dims], closed.xyz_m[:, :dims], atol=1e-6)
    if dims == 2:
        assert np.isnan(closed.xyz_m[:, 2]).all() and np.isnan(closed.cov_m2[:, 2, :]).all()


@pytest.mark.parametrize(("anchors", "dims"), [(ROOM3, 2), (ROOM5, 2), (CUBE6, 3)])
def test_powell_bfgs_trf_and_batched_agree_on_noisy_ranges(anchors: np.ndarray, dims: int) -> None:
    rng = np.random.default_rng(2)
    p = _points(rng, 40, dims)
    r = _ranges(anchors, p, dims) + rng.normal(0, 0.05, (40, len(anchors)))
    fixes = {s: solve(anchors, r, solver=s, dims=dims, sigma_m=0.05)
             for s in (Solver.POWELL, Solver.BFGS, Solver.TRF, Solver.BATCHED)}
    ref = fixes[Solver.TRF]
    for s, fb in fixes.items():
        assert fb.ok.all(), s
        _assert_same_minimum(fb.xyz_m, ref.xyz_m, ref.cov_m2, dims,
                             2e-2 if s is Solver.POWELL else 1e-4)


@pytest.mark.parametrize(("anchors", "dims"), [(ROOM5, 2), (CUBE6, 3)])
def test_errors_are_consistent_with_the_jacobian_covariance(anchors: np.ndarray, dims: int) -> None:
    # With Gaussian range noise sigma and the solution at the least-squares minimum,
    # e^T C^-1 e (normalized estimation error squared) is chi-square with `dims` degrees of
    # freedom to first order. Its mean over n = 2000 fixes has sd sqrt(2 dims / n) <= 0.055;
    # 5 cm noise at 2-6 m ranges keeps the linearization bias far below that.
    rng = np.random.default_rng(3)
    n, sigma = 2000, 0.05
    p = _points(rng, n, dims)
    r = _ranges(anchors, p, dims) + rng.normal(0, sigma, (n, len(anchors)))
    fb = solve_batched(anchors, r, dims=dims, sigma_m=sigma)
    e = fb.xyz_m[:, :dims] - p[:, :dims]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(fb.cov_m2[:, :dims, :dims]), e)
    assert abs(nees.mean() - dims) < 5 * np.sqrt(2 * dims / n)


def test_batched_equals_trf_with_missing_ranges_in_3d() -> None:
    rng = np.random.default_rng(4)
    p = _points(rng, 60, 3)
    r = _ranges(CUBE6, p, 3) + rng.normal(0, 0.03, (60, 6))
    r[rng.random(r.shape) < 0.2] = np.nan
    # With dims + 1 = 4 ranges the cost can have two minima; from one start both solvers
    # must reach the same one.
    x0 = p + rng.normal(0.0, 0.3, p.shape)
    batched = solve_batched(CUBE6, r, dims=3, sigma_m=0.03, x0_m=x0)
    trf = solve_iterative(CUBE6, r, solver="trf", dims=3, sigma_m=0.03, x0_m=x0)
    assert (batched.status == trf.status).all()
    ok = trf.ok
    assert ok.sum() > 40
    _assert_same_minimum(batched.xyz_m[ok], trf.xyz_m[ok], trf.cov_m2[ok], 3)
    np.testing.assert_allclose(batched.cov_m2[ok], trf.cov_m2[ok], rtol=1e-4)
    assert (batched.n_meas == np.isfinite(r).sum(axis=1)).all()


def test_batched_default_start_never_ends_worse_than_trf_from_the_centroid() -> None:
    # Where 4 ranges in 3-D leave two minima, TRF from the anchors' centroid can take the
    # wrong one; the batched path starts from the closed form and may take the other.
    rng = np.random.default_rng(4)
    p = _points(rng, 60, 3)
    r = _ranges(CUBE6, p, 3) + rng.normal(0, 0.03, (60, 6))
    r[rng.random(r.shape) < 0.2] = np.nan
    batched = solve_batched(CUBE6, r, dims=3, sigma_m=0.03)
    trf = solve_iterative(CUBE6, r, solver="trf", dims=3, sigma_m=0.03)
    ok = batched.ok & trf.ok
    def cost(xyz: np.ndarray) -> np.ndarray:
        return np.nansum(((np.linalg.norm(xyz[:, None] - CUBE6, axis=2) - r) / 0.03) ** 2, 1)

    cost_b, cost_t = cost(batched.xyz_m), cost(trf.xyz_m)
    assert (cost_b[ok] <= cost_t[ok] + 1e-6).all()


def test_too_few_ranges_and_nan_ranges() -> None:
    r = _ranges(ROOM3, np.array([[2.0, 2.0, 0.0]] * 3), 2)
    r[1, 0] = np.nan  # a NaN range is a missing range
    for s in Solver:
        fb = solve(ROOM3, r, solver=s, dims=2)
        assert fb.status.tolist() == ["ok", "too_few_measurements", "ok"], s
        assert np.isnan(fb.xyz_m[1]).all()


def test_collinear_anchors_are_singular_geometry() -> None:
    line = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]])
    r = _ranges(line, np.array([[1.0, 2.0, 0.0]]), 2)
    assert solve_closed_form(line, r, dims=2).status[0] == "singular_geometry"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"anchors_m": np.zeros((3, 2))}, r"anchors_m must have shape \(K, 3\)"),
        ({"ranges_m": np.ones((2, 4))}, r"ranges_m must have shape \(n, 3\)"),
        ({"ranges_m": np.array([[1.0, np.inf, 2.0]])}, "infinite range"),
        ({"anchors_m": np.array([[0, 0, 0], [1, np.nan, 0], [0, 1, 0]])}, "non-finite coordinate"),
        ({"dims": 4}, "dims must be 2 or 3"),
        ({"sigma_m": -1.0}, "sigma_m must be positive"),
        ({"solver": "newton"}, "unknown TWR solver 'newton'"),
        ({"bounds_m": (np.ones(3), np.zeros(3)), "solver": "trf"}, "must be below high"),
    ],
)
def test_bad_inputs_raise_naming_the_problem(kwargs: dict, message: str) -> None:
    args = {"anchors_m": ROOM3, "ranges_m": np.ones((1, 3)) * 3.0, "dims": 2, "solver": "batched"}
    args.update(kwargs)
    with pytest.raises(GeometryError, match=message):
        solve(**args)


def test_bounded_solution_stays_in_the_box() -> None:
    # The tag's true place is outside the box; every bounded solver must return a point inside.
    p = np.array([[6.5, 2.0, 0.0]])
    r = _ranges(ROOM3, p, 2)
    box = (np.array([-0.5, -0.5, -1.0]), np.array([5.7, 4.8, 1.0]))
    for s in (Solver.POWELL, Solver.TRF, Solver.BATCHED, Solver.BFGS):
        xy = solve(ROOM3, r, solver=s, dims=2, bounds_m=box).xyz_m[0, :2]
        assert (xy >= box[0][:2] - 1e-9).all() and (xy <= box[1][:2] + 1e-9).all(), s

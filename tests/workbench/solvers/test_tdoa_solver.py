"""Hyperbolic least squares (TRF and batched Gauss-Newton) against seeded synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest
from solver_cases import (
    PAPER_ROOM,
    ROOM_3D,
    error_m,
    make_batch,
    mse_tolerance,
    points_in,
)

from workbench.model.errors import SolverError
from workbench.solvers.crb import crb_tdoa
from workbench.solvers.tdoa import gate_physical, solve_tdoa


def _solve(batch, **kw):
    return solve_tdoa(batch.anchors, batch.pair_a, batch.pair_b, batch.ddiff, dims=batch.dims, **kw)


def _iid_pairs(anchors, truth, sigma_pair_m, seed):
    """Return (pair_a, pair_b, ddiff) against anchor 0 with independent N(0, sigma^2) noise."""
    rng = np.random.default_rng(seed)
    n, k = truth.shape[0], anchors.shape[0]
    dist = np.linalg.norm(truth[:, None, :] - anchors[None], axis=2)
    ddiff = dist[:, 1:] - dist[:, :1] + rng.normal(0.0, sigma_pair_m, (n, k - 1))
    return np.zeros((n, k - 1), dtype=np.int64), np.tile(np.arange(1, k), (n, 1)), ddiff


@pytest.mark.parametrize("use_cov", [False, True])
def test_gn_matches_trf_to_1mm_in_the_3d_room(use_cov: bool) -> None:
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 120, seed=1), 0.045, seed=2)
    kw = {"cov_meas": batch.cov} if use_cov else {"sigma_m": 0.045 * np.sqrt(2)}
    gn, trf = _solve(batch, method="gn", **kw), _solve(batch, method="trf", **kw)
    assert np.all(gn.ok) and np.all(trf.ok)
    assert np.max(np.abs(gn.xyz_m - trf.xyz_m)) < 1e-3
    np.testing.assert_allclose(gn.cov_m2, trf.cov_m2, rtol=1e-3)


@pytest.mark.parametrize("loss", ["soft_l1", "huber"])
def test_gn_matches_trf_to_1mm_with_a_robust_loss_and_outliers(loss: str) -> None:
    truth = points_in(ROOM_3D, 3, 100, seed=3)
    pa, pb, dd = _iid_pairs(ROOM_3D, truth, 0.05, seed=4)
    dd[::3, 2] += 3.0  # a gross outlier in every third fix
    kw = dict(dims=3, sigma_m=0.05, loss=loss, f_scale_m=0.1)
    gn = solve_tdoa(ROOM_3D, pa, pb, dd, method="gn", **kw)
    trf = solve_tdoa(ROOM_3D, pa, pb, dd, method="trf", **kw)
    assert np.all(gn.ok) and np.all(trf.ok)
    assert np.max(np.abs(gn.xyz_m - trf.xyz_m)) < 1e-3


def test_gn_matches_trf_in_the_paper_room_from_the_centroid() -> None:
    batch = make_batch(PAPER_ROOM, 2, points_in(PAPER_ROOM, 2, 150, seed=5), 0.045, seed=6)
    gn = _solve(batch, method="gn", cov_meas=batch.cov)
    trf = _solve(batch, method="trf", cov_meas=batch.cov)
    assert np.all(gn.ok) and np.all(trf.ok)
    assert np.max(np.abs(gn.xyz_m[:, :2] - trf.xyz_m[:, :2])) < 1e-3
    assert np.all(np.isnan(gn.xyz_m[:, 2])) and np.all(np.isnan(gn.cov_m2[:, 2, :]))


@pytest.mark.parametrize(
    ("anchors", "dims", "n"), [(ROOM_3D, 3, 1500), (PAPER_ROOM, 2, 1500)], ids=["3d", "paper-2d"]
)
def test_gn_is_efficient_at_low_noise(anchors: np.ndarray, dims: int, n: int) -> None:
    # At 1 cm the maximum-likelihood fix is unbiased and efficient to first order (second-order
    # terms are ~sigma^2 / range, under 0.1 % of the error), so sum |e|^2 must equal the sum
    # of CRB^2 within the sampling spread of that sum (mse_tolerance, 4 sigma).
    batch = make_batch(anchors, dims, points_in(anchors, dims, n, seed=7), 0.01, seed=8)
    fixes = _solve(batch, cov_meas=batch.cov)
    assert np.all(fixes.ok)
    err = error_m(fixes.xyz_m, batch.truth, dims)
    crb = crb_tdoa(anchors, batch.truth, 0.01, dims)
    ratio = np.sum(err**2) / np.sum(crb**2)
    cov = fixes.cov_m2[:, :dims, :dims]
    assert abs(ratio - 1.0) < mse_tolerance(cov)


def test_paper_room_fix_at_the_papers_point_reaches_the_bound() -> None:
    truth = np.tile([0.0, 2.0, 0.0], (2000, 1))
    batch = make_batch(PAPER_ROOM, 2, truth, 0.045, seed=9)
    fixes = _solve(batch, cov_meas=batch.cov)
    err = error_m(fixes.xyz_m, truth, 2)
    crb = crb_tdoa(PAPER_ROOM, truth[0], 0.045, 2)
    tol = mse_tolerance(fixes.cov_m2[:, :2, :2])
    assert abs(np.mean(np.sum(err**2, axis=1)) / crb**2 - 1.0) < tol


@pytest.mark.parametrize(("anchors", "dims"), [(ROOM_3D, 3), (PAPER_ROOM, 2)], ids=["3d", "2d"])
def test_covariance_matches_the_empirical_scatter(anchors: np.ndarray, dims: int) -> None:
    # NEES = e^T C^-1 e is chi-square with dims degrees of freedom when C is right: its mean
    # over n fixes is dims +- sqrt(2 dims / n); 4 sigma.
    n = 1500
    batch = make_batch(anchors, dims, points_in(anchors, dims, n, seed=10), 0.02, seed=11)
    fixes = _solve(batch, cov_meas=batch.cov)
    err = error_m(fixes.xyz_m, batch.truth, dims)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(fixes.cov_m2[:, :dims, :dims]), err)
    assert abs(nees.mean() - dims) < 4 * np.sqrt(2 * dims / n)


def test_diagonal_sigma_gives_the_covariance_of_independent_pairs() -> None:
    truth = points_in(ROOM_3D, 3, 1500, seed=12)
    pa, pb, dd = _iid_pairs(ROOM_3D, truth, 0.03, seed=13)
    fixes = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3, sigma_m=0.03)
    err = error_m(fixes.xyz_m, truth, 3)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(fixes.cov_m2), err)
    assert abs(nees.mean() - 3) < 4 * np.sqrt(6 / 1500)
    assert np.all(fixes.n_meas == 7)
    # residual RMS: the 7 residuals have 7 - 3 degrees of freedom, E[sum r^2] = 4 sigma^2.
    mean_sq = np.mean(fixes.residual_rms_m**2 * 7)
    assert abs(mean_sq / (4 * 0.03**2) - 1) < 4 * np.sqrt(2 / (4 * 1500))


def _outlier_case(seed: int):
    truth = points_in(ROOM_3D, 3, 200, seed=seed)
    pa, pb, dd = _iid_pairs(ROOM_3D, truth, 0.01, seed=seed + 1)
    dd[:, 3] += 5.0
    return truth, pa, pb, dd


@pytest.mark.parametrize("loss", ["soft_l1", "huber"])
def test_robust_loss_bounds_the_influence_of_a_gross_outlier(loss: str) -> None:
    # At the solution the outlier pulls with psi(r) = rho'(r^2/f^2) r, which for |r| >> f is f
    # (huber) or f / sqrt(1 + f^2/r^2) (soft_l1): growing the outlier from 5 m to 50 m changes
    # psi by < f^3 / (2 * 5^2) = 2e-5 m, so the fix moves by less than that times the geometry
    # gain |(H^T H)^-1 h_o| (< 10 here): well under 1 mm. Least squares moves by ~gain x 45 m,
    # or (50 m exceeds every baseline) runs off and is rejected as diverged.
    truth, pa, pb, dd = _outlier_case(seed=14)
    kw = dict(dims=3, sigma_m=0.01, loss=loss, f_scale_m=0.1)
    far = dd.copy()
    far[:, 3] += 45.0
    near_fix, far_fix = (solve_tdoa(ROOM_3D, pa, pb, d, **kw) for d in (dd, far))
    assert np.all(near_fix.ok) and np.all(far_fix.ok)
    assert np.max(np.linalg.norm(far_fix.xyz_m - near_fix.xyz_m, axis=1)) < 1e-3
    lin_near, lin_far = (solve_tdoa(ROOM_3D, pa, pb, d, dims=3, sigma_m=0.01) for d in (dd, far))
    moved = np.linalg.norm(lin_far.xyz_m - lin_near.xyz_m, axis=1)
    assert np.all(~lin_far.ok | (moved > 1.0))


@pytest.mark.parametrize("loss", ["soft_l1", "huber"])
def test_robust_loss_beats_least_squares_with_a_gross_outlier(loss: str) -> None:
    truth, pa, pb, dd = _outlier_case(seed=14)
    robust = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3, sigma_m=0.01, loss=loss, f_scale_m=0.1)
    linear = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3, sigma_m=0.01)
    err = np.linalg.norm(error_m(robust.xyz_m, truth, 3), axis=1)
    err_lin = np.linalg.norm(error_m(linear.xyz_m, truth, 3), axis=1)
    assert np.all(err < np.where(linear.ok, err_lin, np.inf))
    assert np.median(err) < 0.2 * np.nanmedian(err_lin)


def test_residual_gate_drops_the_outlier_and_the_rest_is_consistent() -> None:
    truth, pa, pb, dd = _outlier_case(seed=15)
    fixes = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3, sigma_m=0.01, loss="soft_l1",
                       f_scale_m=0.03, residual_gate_sigma=5.0)
    assert np.all(fixes.ok)
    assert np.all(fixes.n_meas == 6)
    err = error_m(fixes.xyz_m, truth, 3)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(fixes.cov_m2), err)
    # the outlier's soft_l1 weight (f_scale 3 cm vs 5 m) is gone once it is dropped: chi-square 3.
    assert abs(nees.mean() - 3) < 4 * np.sqrt(6 / len(nees))


def test_residual_gate_leaves_clean_fixes_alone() -> None:
    # A standardised residual above 5 has probability < 6e-7 per measurement.
    truth = points_in(ROOM_3D, 3, 300, seed=16)
    pa, pb, dd = _iid_pairs(ROOM_3D, truth, 0.02, seed=17)
    fixes = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3, sigma_m=0.02, residual_gate_sigma=5.0)
    assert np.all(fixes.ok) and np.all(fixes.n_meas == 7)


def test_residual_gate_rejects_when_no_redundancy_is_left() -> None:
    anchors = ROOM_3D[:5]
    truth = points_in(anchors, 3, 20, seed=18)
    pa, pb, dd = _iid_pairs(anchors, truth, 0.01, seed=19)
    dd[:, 1] += 2.0
    fixes = solve_tdoa(anchors, pa, pb, dd, dims=3, sigma_m=0.01, residual_gate_sigma=5.0)
    assert np.all(fixes.status == "residual_gate")
    assert np.all(np.isnan(fixes.xyz_m)) and np.all(fixes.n_meas == 4)


def test_physical_gate_rejects_impossible_hyperbolae() -> None:
    pa = np.array([[0, 0, 1, -1]])
    pb = np.array([[1, 2, 2, 1]])
    base01 = np.linalg.norm(ROOM_3D[0] - ROOM_3D[1])
    dd = np.array([[base01 - 0.01, 30.0, -(np.linalg.norm(ROOM_3D[1] - ROOM_3D[2]) + 0.2), 0.0]])
    assert gate_physical(ROOM_3D, pa, pb, dd).tolist() == [[True, False, False, False]]
    assert gate_physical(ROOM_3D, pa, pb, dd, margin_m=0.5).tolist() == [[True, False, True, False]]


@pytest.mark.parametrize("use_cov", [False, True])
def test_physical_gate_in_solve_drops_only_the_impossible_measurement(use_cov: bool) -> None:
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 50, seed=20), 0.02, seed=21)
    kw = {"cov_meas": batch.cov} if use_cov else {"sigma_m": 0.03}
    bad = batch.ddiff.copy()
    bad[:, 4] = 40.0  # a wrap fault: tens of metres
    gated = solve_tdoa(ROOM_3D, batch.pair_a, batch.pair_b, bad, dims=3,
                       physical_gate_margin_m=0.0, **kw)
    clean_dd = batch.ddiff.copy()
    clean_dd[:, 4] = np.nan
    clean = solve_tdoa(ROOM_3D, batch.pair_a, batch.pair_b, clean_dd, dims=3, **kw)
    assert np.all(gated.ok) and np.all(gated.n_meas == 6)
    np.testing.assert_allclose(gated.xyz_m, clean.xyz_m, atol=1e-9)
    np.testing.assert_allclose(gated.cov_m2, clean.cov_m2, rtol=1e-9)


def test_a_fix_left_without_measurements_by_the_physical_gate_says_so() -> None:
    pa, pb = np.array([[0, 0, 0]]), np.array([[1, 2, 3]])
    dd = np.array([[50.0, -60.0, 70.0]])
    fixes = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3, physical_gate_margin_m=0.1)
    assert fixes.status.tolist() == ["physical_gate"]


@pytest.mark.parametrize("method", ["gn", "trf"])
def test_an_impossible_hyperbola_without_the_gate_never_gives_an_ok_fix(method: str) -> None:
    # |ddiff| > baseline: least squares runs off towards infinity (or stalls) instead.
    base = np.linalg.norm(PAPER_ROOM[0] - PAPER_ROOM[1])
    dd = np.array([[base + 1.0, 0.5], [-(base + 3.0), 1.0]])
    fixes = solve_tdoa(PAPER_ROOM, np.zeros((2, 2), int), np.tile([1, 2], (2, 1)), dd, dims=2,
                       method=method)
    assert not np.any(fixes.ok) and np.all(np.isnan(fixes.xyz_m))
    assert fixes.status[0] == "diverged"


def test_too_few_measurements() -> None:
    pa, pb = np.array([[0, 0, -1], [0, -1, -1]]), np.array([[1, 2, -1], [1, -1, -1]])
    dd = np.array([[0.5, np.nan, 1.0], [0.3, 0.0, 0.0]])
    fixes = solve_tdoa(ROOM_3D, pa, pb, dd, dims=3)
    assert fixes.status.tolist() == ["too_few_measurements"] * 2
    assert fixes.n_meas.tolist() == [1, 1]
    assert np.all(np.isnan(fixes.xyz_m))


def test_collinear_geometry_is_singular() -> None:
    # Anchors on the x axis and a tag on it: every Jacobian row is along x, y is unobservable.
    anchors = np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0]])
    truth = np.array([[6.0, 0.0, 0.0]])
    dist = np.linalg.norm(truth - anchors, axis=1)
    dd = (dist[1:] - dist[0])[None, :]
    fixes = solve_tdoa(anchors, np.zeros((1, 2), int), np.array([[1, 2]]), dd, dims=2,
                       x0=np.array([[5.0, 0.0, 0.0]]))
    assert fixes.status.tolist() == ["singular_geometry"]


def test_bounds_hold_the_fix_inside_the_box_and_both_methods_agree() -> None:
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 30, seed=22), 0.01, seed=23)
    low, high = np.array([0.0, 0.0, 0.0]), np.array([8.0, 6.0, 0.9])
    gn, trf = (
        _solve(batch, cov_meas=batch.cov, method=m, bounds=(low, high)) for m in ("gn", "trf")
    )
    assert np.all(gn.ok) and np.all(trf.ok)
    assert np.all(gn.xyz_m >= low) and np.all(gn.xyz_m <= high)
    assert np.max(np.abs(gn.xyz_m - trf.xyz_m)) < 1e-3
    # 1 cm noise gives errors of a few cm; a box edge 10 cm or more away leaves a fix free.
    inside = batch.truth[:, 2] < 0.8
    err = np.linalg.norm(error_m(gn.xyz_m, batch.truth, 3), axis=1)
    assert np.all(err[inside] < 0.1)
    assert np.allclose(gn.xyz_m[batch.truth[:, 2] > 1.0, 2], 0.9)


def test_nan_start_rows_start_at_the_centroid() -> None:
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 5, seed=24), 0.01, seed=25)
    x0 = np.full((5, 3), np.nan)
    a = _solve(batch, sigma_m=0.014, method="trf", x0=x0, max_iter=3)
    b = _solve(batch, sigma_m=0.014, method="trf", x0=np.tile(ROOM_3D.mean(0), (5, 1)), max_iter=3)
    np.testing.assert_array_equal(a.xyz_m, b.xyz_m)


def test_an_empty_batch_gives_an_empty_result() -> None:
    empty = np.zeros((0, 3))
    fixes = solve_tdoa(ROOM_3D, empty.astype(int), empty.astype(int), empty, dims=3)
    assert len(fixes) == 0 and fixes.cov_m2.shape == (0, 3, 3)


_GOOD = dict(pair_a=np.zeros((1, 3), int), pair_b=np.array([[1, 2, 3]]), ddiff_m=np.zeros((1, 3)))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"dims": 4}, "dims must be 2 or 3"),
        ({"anchors_m": np.zeros((3, 2))}, r"anchors_m must be \(K, 3\)"),
        ({"pair_a": np.zeros(2, int)}, r"pair_a must be \(n, P\)"),
        ({"pair_b": np.array([[1, 2, 9]])}, "pair_b indices must be"),
        ({"pair_a": np.zeros((1, 3))}, "integer anchor indices"),
        ({"ddiff_m": np.zeros((1, 4))}, "must have one shape"),
        ({"sigma_m": -1.0}, "sigma_m must be finite and > 0"),
        ({"sigma_m": np.ones(5)}, "sigma_m must be a scalar or broadcast"),
        ({"cov_meas": np.ones((1, 3, 3))}, "not positive definite"),
        ({"cov_meas": np.ones((1, 2, 2))}, r"cov_meas must be \(n, P, P\)"),
        ({"cov_meas": np.eye(3)[None] + np.triu(np.ones((3, 3)), 1) * 0.1}, "symmetric"),
        ({"method": "lm"}, "unknown method 'lm'"),
        ({"loss": "cauchy"}, "unknown loss 'cauchy'"),
        ({"f_scale_m": 0.0}, "f_scale_m must be"),
        ({"max_iter": 0}, "max_iter must be"),
        ({"x0": np.zeros((2, 3))}, r"x0 must be \(n, 3\)"),
        ({"bounds": (np.ones(3), np.zeros(3))}, "low < high"),
        ({"bounds": (np.ones(4), np.ones(4))}, "two arrays of 3"),
        ({"residual_gate_sigma": -1.0}, "residual_gate_sigma must be"),
    ],
)
def test_bad_inputs_raise_solver_error(change: dict, match: str) -> None:
    args = {"anchors_m": ROOM_3D, **_GOOD, "dims": 3, **change}
    with pytest.raises(SolverError, match=match):
        solve_tdoa(args.pop("anchors_m"), args.pop("pair_a"), args.pop("pair_b"),
                   args.pop("ddiff_m"), **args)

"""Chan & Ho closed form (and its constrained variant) against seeded synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest
from solver_cases import (
    PAPER_ROOM,
    RECT_ROOM,
    ROOM_3D,
    error_m,
    make_batch,
    mse_tolerance,
    points_in,
)

from workbench.model.errors import SolverError
from workbench.solvers.chan import solve_tdoa_chan
from workbench.solvers.crb import crb_tdoa
from workbench.solvers.tdoa import solve_tdoa

PAPER_BOX = (np.array([-0.5, -0.5, -1.0]), np.array([8.0, 8.0, 1.0]))


def _efficiency(fixes, batch) -> tuple[float, float]:
    """Return (sum |e|^2 / sum CRB^2, its 4-sigma sampling tolerance)."""
    dims = batch.dims
    err = error_m(fixes.xyz_m, batch.truth, dims)
    crb = crb_tdoa(batch.anchors, batch.truth, batch.sigma_m, dims)
    return float(np.sum(err**2) / np.sum(crb**2)), mse_tolerance(fixes.cov_m2[:, :dims, :dims])


def test_exact_case_equals_least_squares_in_the_paper_room() -> None:
    # Three anchors in 2-D: two differences, two unknowns; the quadratic's root is the point
    # where the hyperbolae meet, which least squares also finds (zero residual).
    batch = make_batch(PAPER_ROOM, 2, points_in(PAPER_ROOM, 2, 400, seed=1), 0.045, seed=2)
    chan = solve_tdoa_chan(PAPER_ROOM, batch.toa, dims=2, sigma_m=0.045, bounds=PAPER_BOX)
    gn = solve_tdoa(PAPER_ROOM, batch.pair_a, batch.pair_b, batch.ddiff, dims=2,
                    cov_meas=batch.cov, x0=batch.truth)
    assert np.all(chan.ok) and np.all(gn.ok)
    assert np.max(np.abs(chan.xyz_m[:, :2] - gn.xyz_m[:, :2])) < 1e-6
    assert np.all(chan.residual_rms_m < 1e-9)
    np.testing.assert_allclose(chan.cov_m2[:, :2, :2], gn.cov_m2[:, :2, :2], rtol=1e-6)


def test_exact_case_recovers_the_truth_without_noise_in_3d() -> None:
    anchors = ROOM_3D[[0, 2, 5, 7]]
    truth = points_in(anchors, 3, 200, seed=3)
    batch = make_batch(anchors, 3, truth, 1e-12, seed=4)
    box = (anchors.min(0) - 0.5, anchors.max(0) + 0.5)
    chan = solve_tdoa_chan(anchors, batch.toa, dims=3, bounds=box)
    assert np.all(chan.ok)
    assert np.max(np.abs(chan.xyz_m - truth)) < 1e-6


def test_two_step_reaches_the_bound_at_low_noise_in_the_3d_room() -> None:
    # 1 mm: Chan & Ho's first-order analysis holds, the estimator is efficient (mse_tolerance:
    # the 4-sigma sampling spread of sum |e|^2 for Gaussian errors).
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 1500, seed=5), 0.001, seed=6)
    chan = solve_tdoa_chan(ROOM_3D, batch.toa, dims=3, sigma_m=0.001)
    assert np.all(chan.ok) and np.all(chan.n_meas == 7)
    ratio, tol = _efficiency(chan, batch)
    assert abs(ratio - 1) < tol


def test_two_step_reaches_the_bound_with_five_anchors_in_2d() -> None:
    anchors = np.vstack([RECT_ROOM, [[2.6, 4.3, 0.0]]])
    batch = make_batch(anchors, 2, points_in(anchors, 2, 1500, seed=7), 0.01, seed=8)
    chan = solve_tdoa_chan(anchors, batch.toa, dims=2, sigma_m=0.01)
    assert np.all(chan.ok)
    ratio, tol = _efficiency(chan, batch)
    assert abs(ratio - 1) < tol


@pytest.mark.parametrize("sigma_m", [0.001, 0.045])
def test_constrained_variant_reaches_the_bound_with_four_anchors_in_2d(sigma_m: float) -> None:
    batch = make_batch(RECT_ROOM, 2, points_in(RECT_ROOM, 2, 1500, seed=9), sigma_m, seed=10)
    chan = solve_tdoa_chan(RECT_ROOM, batch.toa, dims=2, sigma_m=sigma_m, variant="constrained")
    assert np.all(chan.ok)
    ratio, tol = _efficiency(chan, batch)
    assert abs(ratio - 1) < tol
    err = error_m(chan.xyz_m, batch.truth, 2)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(chan.cov_m2[:, :2, :2]), err)
    assert abs(nees.mean() - 2) < 4 * np.sqrt(4 / len(nees))


def test_two_step_holds_on_the_rectangle_axis_where_its_closed_form_breaks_down() -> None:
    # With four anchors in 2-D step 1 is a square system, singular where the tag is on the
    # rectangle's axis y = 2.15 (two pairs of equal ranges make its rows dependent): even at
    # 0.1 mm of noise the closed-form two-step fix is off by far more than the bound there
    # (the first assertion, on step 2 alone); the Gauss-Newton refinement of the best
    # closed-form candidate brings it to the bound, as the constrained variant is.
    truth = np.column_stack([np.linspace(0.8, 4.4, 200), np.full(200, 2.15), np.zeros(200)])
    batch = make_batch(RECT_ROOM, 2, truth, 1e-4, seed=11)
    crb = crb_tdoa(RECT_ROOM, truth, 1e-4, 2)
    two = solve_tdoa_chan(RECT_ROOM, batch.toa, dims=2, sigma_m=1e-4)
    con = solve_tdoa_chan(RECT_ROOM, batch.toa, dims=2, sigma_m=1e-4, variant="constrained")
    err_two = np.linalg.norm(error_m(two.xyz_m, truth, 2), axis=1)
    err_con = np.linalg.norm(error_m(con.xyz_m, truth, 2), axis=1)
    closed = _closed_form_two_step(batch.toa)
    assert np.nanmedian(np.linalg.norm(closed - truth[:, :2], axis=1) / crb) > 10
    # chi-square with 2 dof: |e| / CRB > 4 has probability exp(-8) = 3e-4 per fix.
    assert np.all(con.ok) and np.all(err_con / crb < 4)
    assert np.all(two.ok) and np.all(err_two / crb < 4)


def _closed_form_two_step(toa: np.ndarray) -> np.ndarray:
    """Return Chan & Ho's step-2 fixes (n, 2) without the refinement (reference anchor 0)."""
    from unittest import mock

    import workbench.solvers.chan as chan_mod

    with mock.patch.object(chan_mod, "_refine", lambda starts, *a, **k: starts[0]):
        fixes = chan_mod.solve_tdoa_chan(RECT_ROOM, toa, dims=2, sigma_m=1e-4)
    return fixes.xyz_m[:, :2]


def test_reference_choice_does_not_move_a_noise_free_fix() -> None:
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 50, seed=12), 1e-12, seed=13)
    fixes = [solve_tdoa_chan(ROOM_3D, batch.toa, dims=3, ref=r).xyz_m for r in (0, 3, 6)]
    for xyz in fixes:
        assert np.max(np.abs(xyz - batch.truth)) < 1e-6


def test_missing_arrivals_fall_back_per_epoch() -> None:
    batch = make_batch(ROOM_3D, 3, points_in(ROOM_3D, 3, 4, seed=14), 1e-12, seed=15)
    toa = batch.toa.copy()
    toa[1, [1, 2, 3]] = np.nan  # 5 left: two-step
    toa[2, [1, 2, 3, 4]] = np.nan  # 4 left: the exact case
    toa[3, [0, 1, 2, 3, 4]] = np.nan  # 3 left: too few
    box = (ROOM_3D.min(0) - 0.5, ROOM_3D.max(0) + 0.5)
    chan = solve_tdoa_chan(ROOM_3D, toa, dims=3, bounds=box)
    assert chan.status.tolist() == ["ok", "ok", "ok", "too_few_measurements"]
    assert chan.n_meas.tolist() == [7, 4, 3, 2]
    assert np.max(np.abs(chan.xyz_m[:3] - batch.truth[:3])) < 1e-6
    missing = solve_tdoa_chan(ROOM_3D, toa, dims=3, ref=0, bounds=box)
    assert missing.status[3] == "missing_reference"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"toa_m": np.zeros((2, 7))}, r"toa_m must be \(n, K\)"),
        ({"ref": 9}, "ref must be None or an anchor index"),
        ({"sigma_m": 0.0}, "sigma_m must be finite and > 0"),
        ({"variant": "three-step"}, "unknown variant"),
        ({"dims": 1}, "dims must be 2 or 3"),
    ],
)
def test_bad_inputs_raise(kwargs: dict, match: str) -> None:
    args = {"toa_m": np.zeros((2, 8)), "dims": 3, **kwargs}
    with pytest.raises(SolverError, match=match):
        solve_tdoa_chan(ROOM_3D, args.pop("toa_m"), **args)

"""Two-anchor mode: the mirror resolved by the box and by history; fixes kept in bounds."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.model.errors import GeometryError
from workbench.solvers.twoanchor import HistoryConfig, mirror_point_m, solve_with_history
from workbench.solvers.twr import Solver

A1, A2, A3 = (5.2, 4.3, 0.0), (0.0, 0.0, 0.0), (0.0, 4.3, 0.0)
BOX = (np.array([-0.5, -0.5, -1.0]), np.array([5.7, 4.8, 1.0]))  # the paper room + 0.5 m
SIGMA = 0.05
ITERATIVE = [Solver.POWELL, Solver.BFGS, Solver.TRF, Solver.BATCHED]
# chi-square(2) exceeds 30 with probability exp(-15) = 3e-7: a fix farther than that from
# the truth, in its own covariance, is a wrong solution, not noise.
NEES_MAX = 30.0


def _noisy_ranges(anchors: np.ndarray, p: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.linalg.norm(p[:, None, :2] - anchors[None, :, :2], axis=2)
    return r + rng.normal(0.0, SIGMA, r.shape)


def _nees(fb, p: np.ndarray) -> np.ndarray:
    e = fb.xyz_m[:, :2] - p[:, :2]
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(fb.cov_m2[:, :2, :2]), e)


def _arc(n: int) -> np.ndarray:
    # A path below the A1-A2 diagonal, 1.3 m from it at its centre: its mirror images lie
    # inside the room, so only history can tell them apart.
    ang = np.linspace(0, 2 * np.pi, n)
    return np.column_stack([3.5 + 0.6 * np.cos(ang), 1.2 + 0.6 * np.sin(ang), np.zeros(n)])


def test_mirror_point_in_2d_and_3d() -> None:
    line = np.array([[0.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(mirror_point_m(np.array([1.0, 2.0]), line), [1.0, -2.0])
    plane = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [0.0, 5.0, 1.0]])
    np.testing.assert_allclose(mirror_point_m(np.array([1.0, 1.0, 3.5]), plane), [1.0, 1.0, -1.5])


@pytest.mark.parametrize("solver", ITERATIVE)
def test_box_resolves_the_mirror_of_a_wall_baseline(solver: Solver) -> None:
    # A2 and A3 both stand on the wall x = 0: the mirror image of a tag at x > 0.5 m is at
    # -x, outside the box. No history is given.
    anchors = np.array([A2, A3])
    rng = np.random.default_rng(8)
    p = np.column_stack([rng.uniform(0.8, 5.0, 60), rng.uniform(0.3, 4.0, 60), np.zeros(60)])
    fb = solve_with_history(anchors, _noisy_ranges(anchors, p, 1), HistoryConfig(solver, BOX),
                            dims=2, sigma_m=SIGMA)
    assert fb.ok.all()
    assert (_nees(fb, p) < NEES_MAX).all()


@pytest.mark.parametrize("solver", ITERATIVE)
def test_history_resolves_the_mirror_of_a_diagonal_baseline(solver: Solver) -> None:
    anchors = np.array([A1, A2])
    p = _arc(80)
    r = _noisy_ranges(anchors, p, 2)
    cfg = HistoryConfig(solver, BOX, start_m=p[0] + np.array([0.3, -0.2, 0.0]))
    fb = solve_with_history(anchors, r, cfg, dims=2, sigma_m=SIGMA)
    # Where the arc nears the baseline, noise can leave the two circles apart (r1 + r2 below
    # the baseline): the least-squares point is then on the baseline, where the range
    # Jacobian has rank 1 - no fix ("singular_geometry"; the LM "no_convergence"), and the
    # history is kept for the next one.
    apart = r.sum(axis=1) < np.linalg.norm(np.subtract(A1, A2))
    assert 0 < apart.sum() <= 3
    if solver is Solver.POWELL:
        # There the circles also meet at a shallow angle: the cost valley is long and thin,
        # Powell's direction set collapses and it runs out of evaluations on a few more
        # fixes - reported as no_convergence, never as a wrong fix.
        assert fb.ok.mean() >= 0.95
    else:
        assert (fb.ok | apart).all()
    assert set(fb.status[~fb.ok]) <= {"no_convergence", "singular_geometry"}
    assert (_nees(fb, p)[fb.ok] < NEES_MAX).all()


def test_without_history_a_mirror_inside_the_box_is_ambiguous() -> None:
    anchors = np.array([A1, A2])
    p = _arc(20)
    fb = solve_with_history(anchors, _noisy_ranges(anchors, p, 3), HistoryConfig(Solver.TRF, BOX),
                            dims=2, sigma_m=SIGMA)
    assert (fb.status == "ambiguous_mirror").all()
    assert np.isnan(fb.xyz_m).all()


def test_a_full_fix_gives_the_history_two_anchor_fixes_then_follow() -> None:
    anchors = np.array([A1, A2, A3])
    p = _arc(40)
    r = _noisy_ranges(anchors, p, 4)
    r[1:, 2] = np.nan  # only the first epoch has the third anchor
    fb = solve_with_history(anchors, r, HistoryConfig(Solver.TRF, BOX), dims=2, sigma_m=SIGMA)
    assert fb.ok.all() and fb.n_meas.tolist() == [3] + [2] * 39
    assert (_nees(fb, p) < NEES_MAX).all()


@pytest.mark.parametrize("solver", ITERATIVE)
def test_fixes_stay_in_a_tight_box(solver: Solver) -> None:
    # The tag hugs the wall the two anchors stand on; noise often leaves the circles
    # without an intersection, and the unconstrained minimum would fall outside the box.
    anchors = np.array([A2, A3])
    box = (np.array([0.05, 0.2, -1.0]), np.array([5.2, 4.1, 1.0]))
    p = np.column_stack([np.full(50, 0.12), np.linspace(0.5, 3.8, 50), np.zeros(50)])
    fb = solve_with_history(anchors, _noisy_ranges(anchors, p, 5), HistoryConfig(solver, box),
                            dims=2, sigma_m=SIGMA)
    xy = fb.xyz_m[fb.ok, :2]
    assert len(xy) == 50
    assert (xy >= box[0][:2] - 1e-9).all() and (xy <= box[1][:2] + 1e-9).all()


def test_closed_form_takes_no_two_anchor_rows() -> None:
    anchors = np.array([A1, A2, A3])
    p = _arc(3)
    r = _noisy_ranges(anchors, p, 6)
    r[1, 0] = np.nan
    fb = solve_with_history(anchors, r, HistoryConfig(Solver.CLOSED, BOX), dims=2, sigma_m=SIGMA)
    assert fb.status.tolist() == ["ok", "too_few_measurements", "ok"]


def test_bad_start_and_box_are_refused() -> None:
    anchors = np.array([A1, A2])
    r = _noisy_ranges(anchors, _arc(2), 7)
    with pytest.raises(GeometryError, match="start_m"):
        bad_start = HistoryConfig(Solver.TRF, BOX, start_m=np.array([np.nan, 0.0]))
        solve_with_history(anchors, r, bad_start)
    with pytest.raises(GeometryError, match="must be below high"):
        solve_with_history(anchors, r, HistoryConfig(Solver.TRF, (BOX[1], BOX[0])))

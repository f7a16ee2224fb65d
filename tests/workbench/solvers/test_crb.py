"""Cramer-Rao bounds against hand-derived cases and identities."""

from __future__ import annotations

import numpy as np
import pytest
from solver_cases import PAPER_ROOM, ROOM_3D, points_in

from workbench.model.errors import SolverError
from workbench.solvers.crb import crb_tdoa, crb_toa


def test_toa_bound_with_anchors_on_the_axes() -> None:
    # Unit vectors +-x, +-y: FIM = 2 I / sigma^2, so sqrt(trace(FIM^-1)) = sigma.
    anchors = np.array([[3.0, 0, 0], [-2.0, 0, 0], [0, 5.0, 0], [0, -1.0, 0]])
    assert crb_toa(anchors, np.zeros(3), 0.1, 2) == pytest.approx(0.1, rel=1e-12)
    # In 3-D with +-z as well: FIM = 2 I3 / sigma^2, bound sigma sqrt(3/2).
    anchors3 = np.vstack([anchors, [[0, 0, 2.0], [0, 0, -4.0]]])
    assert crb_toa(anchors3, np.zeros(3), 0.1, 3) == pytest.approx(0.1 * np.sqrt(1.5), rel=1e-12)


def test_tdoa_bound_for_an_equilateral_triangle() -> None:
    # Anchors at 0, 120, 240 degrees around the tag: the unit vectors sum to zero, so the
    # unknown common offset costs nothing and FIM = U^T U / sigma^2 = 1.5 I / sigma^2;
    # the bound is sigma sqrt(2 / 1.5) for every choice of reference.
    ang = np.deg2rad([0.0, 120.0, 240.0])
    anchors = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(3)]) * 4.0
    for ref in range(3):
        assert crb_tdoa(anchors, np.zeros(3), 0.05, 2, ref=ref) == pytest.approx(
            0.05 * np.sqrt(4 / 3), rel=1e-12
        )


@pytest.mark.parametrize(("anchors", "dims"), [(ROOM_3D, 3), (PAPER_ROOM, 2)])
def test_tdoa_bound_equals_toa_with_an_unknown_offset(anchors: np.ndarray, dims: int) -> None:
    # Eliminating an unknown common offset from K arrivals leaves U^T (I - 1 1^T / K) U / sigma^2,
    # the same information as K - 1 differences with R = sigma^2 (I + 1 1^T).
    pts = points_in(anchors, dims, 20, seed=1)
    got = crb_tdoa(anchors, pts, 0.03, dims, ref=1)
    diff = pts[:, None, :dims] - anchors[None, :, :dims]
    u = diff / np.linalg.norm(diff, axis=2)[:, :, None]
    k = len(anchors)
    proj = np.eye(k) - 1.0 / k
    fim = np.einsum("nki,kl,nlj->nij", u, proj, u) / 0.03**2
    want = np.sqrt(np.trace(np.linalg.inv(fim), axis1=1, axis2=2))
    np.testing.assert_allclose(got, want, rtol=1e-10)
    np.testing.assert_allclose(crb_tdoa(anchors, pts, 0.03, dims, ref=0), want, rtol=1e-10)


def test_bounds_scale_with_sigma_and_vectorize() -> None:
    pts = points_in(ROOM_3D, 3, 5, seed=2)
    one = np.array([crb_tdoa(ROOM_3D, p, 0.01, 3) for p in pts])
    np.testing.assert_allclose(crb_tdoa(ROOM_3D, pts, 0.03, 3), 3 * one, rtol=1e-12)
    assert isinstance(crb_toa(ROOM_3D, pts[0], 0.01, 3), float)


def test_tdoa_bound_exceeds_the_toa_bound() -> None:
    # Not knowing the emission time can only lose information.
    pts = points_in(ROOM_3D, 3, 50, seed=3)
    assert np.all(crb_tdoa(ROOM_3D, pts, 0.05, 3) >= crb_toa(ROOM_3D, pts, 0.05, 3))


def test_collinear_geometry_has_an_infinite_bound() -> None:
    anchors = np.array([[0.0, 0, 0], [2.0, 0, 0], [5.0, 0, 0]])
    assert crb_tdoa(anchors, np.array([7.0, 0, 0]), 0.05, 2) == np.inf


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: crb_tdoa(ROOM_3D, ROOM_3D[2], 0.05, 3), "coincides with an anchor"),
        (lambda: crb_tdoa(ROOM_3D, np.zeros(3), 0.05, 3, ref=8), "ref must be"),
        (lambda: crb_tdoa(ROOM_3D, np.zeros(2), 0.05, 3), "p_m must be"),
        (lambda: crb_toa(ROOM_3D, np.zeros(3), 0.0, 3), "sigma_m must be"),
        (lambda: crb_toa(ROOM_3D, np.zeros(3), 0.1, 1), "dims must be 2 or 3"),
    ],
)
def test_bad_inputs_raise(call, match: str) -> None:
    with pytest.raises(SolverError, match=match):
        call()

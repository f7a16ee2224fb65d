"""Closed-form stacked 2 x 2 / 3 x 3 algebra agrees with numpy's LAPACK routines."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.solvers.small import inv_spd_small, solve_small

RATIO = 1e-12


def _spd(n: int, d: int, seed: int) -> np.ndarray:
    """Return n random SPD matrices with condition numbers spread over 1 .. 1e8."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, d, d)))
    lam = 10.0 ** rng.uniform(-4, 4, size=(n, d))
    return np.einsum("nij,nj,nkj->nik", q, lam, q)


@pytest.mark.parametrize("d", [2, 3, 4])
def test_solve_matches_lapack(d: int) -> None:
    a = _spd(2000, d, d)
    b = np.random.default_rng(10 + d).normal(size=(2000, d))
    want = np.linalg.solve(a, b[:, :, None])[:, :, 0]
    # Condition numbers reach 1e8 here: those above COND_MAX go to LAPACK, the rest lose
    # at most about COND_MAX^2 eps = 2e-8 relative in the closed form (measured: 3e-10).
    got = solve_small(a, b)
    err = np.linalg.norm(got - want, axis=1) / np.linalg.norm(want, axis=1)
    assert err.max() < 2e-8


@pytest.mark.parametrize("d", [2, 3])
def test_inverse_and_singular_flag_match_eigvalsh(d: int) -> None:
    a = _spd(1000, d, 20 + d)
    # Exactly singular rows (rank d - 1), and rows just either side of the eigenvalue ratio.
    v = np.random.default_rng(30).normal(size=(1000, d))
    a[:100] = np.einsum("ni,nj->nij", v[:100], v[:100]) + (d == 3) * np.einsum(
        "ni,nj->nij", v[100:200], v[100:200])
    q, _ = np.linalg.qr(np.random.default_rng(31).normal(size=(100, d, d)))
    lam = np.ones((100, d))
    lam[:, 0] = np.where(np.arange(100) % 2 == 0, 0.5, 2.0) * RATIO
    a[200:300] = np.einsum("nij,nj,nkj->nik", q, lam, q)
    inv, singular = inv_spd_small(a, RATIO)
    eig = np.linalg.eigvalsh(a)
    want_singular = ~(eig[:, 0] > RATIO * eig[:, -1])
    assert np.array_equal(singular, want_singular)
    assert want_singular[:100].all() and want_singular[200:300].sum() == 50
    assert np.isnan(inv[singular]).all()
    good = ~singular & (eig[:, 0] > 1e-6 * eig[:, -1])  # well enough conditioned to compare
    want = np.linalg.inv(a[good])
    err = np.linalg.norm(inv[good] - want, axis=(1, 2)) / np.linalg.norm(want, axis=(1, 2))
    assert err.max() < 2e-8  # as for the solve


def test_singular_solve_gives_non_finite_rows_without_warning() -> None:
    a = np.zeros((2, 3, 3))
    a[1] = np.eye(3)
    with np.errstate(all="raise"):
        x = solve_small(a, np.ones((2, 3)))
    assert not np.isfinite(x[0]).any() and np.allclose(x[1], 1.0)

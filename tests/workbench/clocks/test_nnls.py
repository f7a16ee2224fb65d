"""The numpy non-negative least squares against scipy's (the same Lawson-Hanson path), its
optimality conditions, and its errors on bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import nnls as scipy_nnls

from workbench.clocks.nnls import NnlsError, nnls

#: The column of :func:`_problems`' fifth problem that repeats its column 3.
_DUPLICATE = 7


def _problems(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return seeded problems of the shapes the identification solves, degenerate ones too.

    The fifth has two identical columns (3 and :data:`_DUPLICATE`): its solutions of least
    residual share one coefficient between them in any split.
    """
    rng = np.random.default_rng(seed)
    tall = rng.standard_normal((80, 16))
    square = np.triu(rng.standard_normal((12, 12))) + 3.0 * np.eye(12)
    wide = rng.standard_normal((5, 9))
    zero_cols = tall.copy()
    zero_cols[:, [2, 6, 10]] = 0.0  # terms left out of the model
    duplicate = tall.copy()
    duplicate[:, _DUPLICATE] = duplicate[:, 3]
    scales = 10.0 ** rng.uniform(18.0, 23.0, 16)  # the Allan fit's columns differ by decades
    scaled = tall * scales
    out = []
    for a in (tall, square, wide, zero_cols, duplicate, scaled):
        x_true = np.where(rng.random(a.shape[1]) < 0.5, 0.0, rng.random(a.shape[1]))
        x_true /= np.max(np.abs(a), axis=0).clip(min=1.0)
        out.append((a, a @ x_true + 0.1 * np.abs(a @ x_true).max() * rng.standard_normal(len(a))))
    return out


@pytest.mark.parametrize("seed", range(20))
def test_nnls_finds_scipys_solution_with_the_same_active_terms(seed: int) -> None:
    for i, (a, b) in enumerate(_problems(seed)):
        x, rnorm = nnls(a, b, maxiter=50 * a.shape[1])
        ref, ref_rnorm = scipy_nnls(a, b, maxiter=50 * a.shape[1])
        if i == 4:  # which of two identical columns is used is round-off's choice
            assert np.count_nonzero(x[[3, _DUPLICATE]]) <= 1
            x[3], x[_DUPLICATE] = x[3] + x[_DUPLICATE], 0.0
            ref[3], ref[_DUPLICATE] = ref[3] + ref[_DUPLICATE], 0.0
        assert np.array_equal(x > 0, ref > 0)
        scale = np.max(np.abs(ref)) or 1.0
        np.testing.assert_allclose(x, ref, rtol=0, atol=1e-10 * scale)
        assert rnorm == pytest.approx(ref_rnorm, rel=1e-9, abs=1e-12 * np.linalg.norm(b))


@pytest.mark.parametrize("seed", range(5))
def test_nnls_meets_the_optimality_conditions(seed: int) -> None:
    for a, b in _problems(seed):
        x, _ = nnls(a, b)
        w = a.T @ (b - a @ x)  # the dual: 0 on the active terms, <= 0 on the others
        tol = 1e-9 * np.linalg.norm(a, axis=0) * np.linalg.norm(b)
        assert np.all(x >= 0.0)
        assert np.all(np.abs(w[x > 0]) <= tol[x > 0])
        assert np.all(w[x == 0] <= tol[x == 0])


def test_nnls_solves_a_problem_with_a_known_optimum() -> None:
    a = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    x, rnorm = nnls(a, np.array([2.0, 1.0, 1.0]))
    np.testing.assert_allclose(x, [1.5, 1.0], rtol=1e-14)
    assert rnorm == pytest.approx(np.sqrt(0.5), rel=1e-14)
    x, rnorm = nnls(a, np.array([-1.0, -1.0, -1.0]))
    assert np.array_equal(x, [0.0, 0.0])
    assert rnorm == pytest.approx(np.sqrt(3.0), rel=1e-14)


def test_nnls_uses_one_of_two_identical_columns() -> None:
    a = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    x, rnorm = nnls(a, np.array([1.0, 2.0, 1.0, 2.0]))
    assert np.count_nonzero(x[:2]) == 1
    np.testing.assert_allclose([x[0] + x[1], x[2]], [1.0, 1.0], rtol=1e-14)
    assert rnorm < 1e-14


def test_nnls_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match=r"needs a \(m, n\) and b \(m,\), got \(3, 2\) and \(4,\)"):
        nnls(np.ones((3, 2)), np.ones(4))
    with pytest.raises(ValueError, match="needs a"):
        nnls(np.ones(3), np.ones(3))


def test_nnls_rejects_nan_and_inf() -> None:
    a = np.ones((3, 2))
    a[1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        nnls(a, np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        nnls(np.ones((3, 2)), np.array([1.0, np.inf, 0.0]))


def test_nnls_says_when_its_step_budget_runs_out() -> None:
    a, b = _problems(0)[0]
    with pytest.raises(NnlsError, match=r"within 2 passive-set steps \(80 x 16 problem\)"):
        nnls(a, b, maxiter=2)

"""The TDoA measurement builder: pairs, correlated covariance, gating, reference invariance."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.measurements.params import MeasurementParams, PairMode, Reference
from workbench.measurements.tdoa import build_tdoa
from workbench.model.constants import TICK_M
from workbench.pipelines.solve import predicted_ddiff_m
from workbench.solvers.tdoa import gate_physical, solve_tdoa

ANCHORS = np.array([[0, 0, 0], [6, 0, 0], [6, 5, 0], [0, 5, 0]], dtype=float)


def _times(p: np.ndarray, missing: tuple[int, ...] = ()) -> np.ndarray:
    t = np.linalg.norm(ANCHORS - p, axis=1) / TICK_M + 1e6  # arrivals in ticks, common offset
    t[list(missing)] = np.nan
    return t[None, :]


def test_reference_pairs_are_differences_against_the_first_anchor_heard() -> None:
    p = np.array([2.0, 1.5, 0.0])
    b = build_tdoa(
        _times(p, missing=(0,)),
        np.zeros((1, 4)),
        np.full((1, 4), -80.0),
        ANCHORS,
        2,
        MeasurementParams(),
        rx_var_ticks2=1.0,
        physical_margin_m=None,
    )
    assert b.pair_a[0].tolist() == [1, 1, -1]
    assert b.pair_b[0].tolist() == [2, 3, -1]
    d = np.linalg.norm(ANCHORS - p, axis=1)
    np.testing.assert_allclose(b.ddiff_m[0, :2], [d[2] - d[1], d[3] - d[1]], atol=1e-9)
    assert b.n_anchors.tolist() == [3]


def test_reference_covariance_is_sigma2_times_identity_plus_ones() -> None:
    # equal arrival variances v: R = v (I + 1 1^T) on the used block, identity on padding
    v_ticks2 = 4.0
    b = build_tdoa(
        _times(np.array([1.0, 1.0, 0.0]), missing=(3,)),
        np.zeros((1, 4)),
        np.full((1, 4), -80.0),
        ANCHORS,
        2,
        MeasurementParams(),
        v_ticks2,
        None,
    )
    v = v_ticks2 * TICK_M**2
    np.testing.assert_allclose(b.cov_m2[0, :2, :2], v * (np.eye(2) + np.ones((2, 2))))
    np.testing.assert_allclose(b.cov_m2[0, 2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(b.sigma_m[0, :2], np.sqrt(2 * v))


def test_clock_variances_enter_the_covariance_per_anchor() -> None:
    clock = np.array([[1.0, 2.0, 3.0, 4.0]])
    b = build_tdoa(
        _times(np.array([1.0, 1.0, 0.0])),
        clock,
        np.full((1, 4), -80.0),
        ANCHORS,
        2,
        MeasurementParams(),
        0.5,
        None,
    )
    v = (clock[0] + 0.5) * TICK_M**2
    expect = v[0] * np.ones((3, 3)) + np.diag(v[1:])
    np.testing.assert_allclose(b.cov_m2[0], expect)


def test_all_pairs_mode_lists_each_pair_once_with_independent_sigma() -> None:
    b = build_tdoa(
        _times(np.array([1.0, 2.0, 0.0])),
        np.zeros((1, 4)),
        np.full((1, 4), -80.0),
        ANCHORS,
        2,
        MeasurementParams(pairs=PairMode.ALL),
        1.0,
        None,
    )
    assert b.cov_m2 is None
    pairs = set(zip(b.pair_a[0].tolist(), b.pair_b[0].tolist()))
    assert pairs == {(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)}
    np.testing.assert_allclose(b.sigma_m[0], np.sqrt(2.0) * TICK_M)


def test_physical_gate_drops_a_difference_longer_than_its_baseline() -> None:
    t = _times(np.array([1.0, 1.0, 0.0]))
    t[0, 2] += 20.0 / TICK_M  # anchor 2 stamped 20 m late: |d| > its 7.8 m baseline to anchor 0
    b = build_tdoa(
        t,
        np.zeros((1, 4)),
        np.full((1, 4), -80.0),
        ANCHORS,
        2,
        MeasurementParams(),
        1.0,
        physical_margin_m=0.0,
    )
    assert b.gated[0].tolist() == [False, True, False]
    assert np.isnan(b.ddiff_m[0, 1]) and np.isfinite(b.measured_m[0, 1])


def test_strongest_reference_is_the_highest_received_power() -> None:
    rxp = np.array([[-85.0, -70.0, -90.0, -80.0]])
    b = build_tdoa(
        _times(np.array([1.0, 1.0, 0.0])),
        np.zeros((1, 4)),
        rxp,
        ANCHORS,
        2,
        MeasurementParams(reference=Reference.STRONGEST),
        1.0,
        None,
    )
    assert set(b.pair_a[0].tolist()) == {1}


def test_weighted_fix_does_not_depend_on_the_reference_anchor() -> None:
    # With R = diag(v_b) + v_ref 1 1^T the generalized least-squares solution is the same for
    # every choice of reference; only a wrong (diagonal) covariance would make it depend on it.
    rng = np.random.default_rng(3)
    p = np.array([2.2, 3.1, 0.0])
    n = 50
    t = np.repeat(_times(p), n, axis=0) + rng.standard_normal((n, 4)) * 10.0
    var = rng.uniform(50, 400, (n, 4))
    fixes = []
    for choice, rxp in (
        (Reference.FIRST, np.zeros((n, 4))),
        (Reference.STRONGEST, np.tile([-90.0, -80, -70, -60], (n, 1))),
    ):
        b = build_tdoa(t, var, rxp, ANCHORS, 2, MeasurementParams(reference=choice), 0.0, None)
        f = solve_tdoa(
            ANCHORS, b.pair_a, b.pair_b, b.ddiff_m, dims=2, cov_meas=b.cov_m2, method="gn"
        )
        fixes.append(f.xyz_m[:, :2])
    np.testing.assert_allclose(fixes[0], fixes[1], atol=1e-6)


def test_missing_times_leave_padding() -> None:
    t = np.vstack([_times(np.array([1.0, 1.0, 0.0])), np.full((1, 4), np.nan)])
    b = build_tdoa(t, np.zeros((2, 4)), np.zeros((2, 4)), ANCHORS, 2, MeasurementParams(), 1.0, 0.0)
    assert (b.pair_a[1] == -1).all() and b.n_anchors.tolist() == [4, 0]


@pytest.mark.parametrize("pairs", list(PairMode))
def test_measurements_are_exact_for_noise_free_times(pairs: PairMode) -> None:
    p = np.array([4.0, 0.5, 0.0])
    b = build_tdoa(
        _times(p),
        np.zeros((1, 4)),
        np.zeros((1, 4)),
        ANCHORS,
        2,
        MeasurementParams(pairs=pairs),
        1.0,
        0.0,
    )
    used = b.used[0]
    d = np.linalg.norm(ANCHORS - p, axis=1)
    np.testing.assert_allclose(
        b.ddiff_m[0, used], d[b.pair_b[0, used]] - d[b.pair_a[0, used]], atol=1e-9
    )


def test_without_clock_variance_every_arrival_has_the_stamp_variance() -> None:
    b = build_tdoa(
        _times(np.array([1.0, 1.0, 0.0])),
        np.full((1, 4), 50.0),
        np.zeros((1, 4)),
        ANCHORS,
        2,
        MeasurementParams(clock_variance=False),
        2.0,
        None,
    )
    v = 2.0 * TICK_M**2
    np.testing.assert_allclose(b.cov_m2[0], v * (np.eye(3) + np.ones((3, 3))))


def test_a_gated_measurement_leaves_identity_in_its_row_and_column_of_the_covariance() -> None:
    # the middle difference is gated (as in the physical-gate test): it drops out of the
    # correlated block, like padding, so the solver's whitening ignores it
    t = _times(np.array([1.0, 1.0, 0.0]))
    t[0, 2] += 20.0 / TICK_M
    b = build_tdoa(t, np.zeros((1, 4)), np.zeros((1, 4)), ANCHORS, 2, MeasurementParams(), 1.0, 0.0)
    v = TICK_M**2
    assert b.gated[0].tolist() == [False, True, False]
    np.testing.assert_array_equal(b.cov_m2[0, 1], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(b.cov_m2[0, :, 1], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(b.cov_m2[0][np.ix_([0, 2], [0, 2])], v * (np.eye(2) + 1.0))


def _random_pairs(rng: np.random.Generator, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (pair_a, pair_b) (n, k - 1) over k anchors with padding (-1) mixed in."""
    a = rng.integers(0, k, (n, k - 1))
    b = rng.integers(0, k, (n, k - 1))
    pad = rng.random((n, k - 1)) < 0.2
    return np.where(pad, -1, a), np.where(pad, -1, b)


@pytest.mark.parametrize("dims", [2, 3])
def test_the_gate_and_the_residual_geometry_equal_the_per_pair_formulas(dims: int) -> None:
    # The vectorised forms look distances and baselines up in per-fix / K x K tables; the
    # same floating-point operations per pair, so equal to the last bit.
    rng = np.random.default_rng(dims)
    anchors = rng.uniform(-10, 10, (7, 3))
    a, b = _random_pairs(rng, 500, 7)
    dd = rng.normal(0, 8, a.shape)
    dd[rng.random(a.shape) < 0.1] = np.nan
    used = (a >= 0) & (b >= 0) & np.isfinite(dd)
    pa, pb = np.where(used, a, 0), np.where(used, b, 0)
    base = np.linalg.norm(anchors[pa, :dims] - anchors[pb, :dims], axis=-1)
    with np.errstate(invalid="ignore"):
        want = used & (np.abs(dd) < base + 0.3)
    np.testing.assert_array_equal(gate_physical(anchors, a, b, dd, 0.3, dims=dims), want)
    xyz = rng.uniform(-12, 12, (500, 3))
    xyz[::17] = np.nan  # unsolved fixes
    p = xyz[:, None, :dims]
    da = np.linalg.norm(p - anchors[np.maximum(a, 0), :dims], axis=2)
    db = np.linalg.norm(p - anchors[np.maximum(b, 0), :dims], axis=2)
    want_dd = np.where((a >= 0) & (b >= 0), db - da, np.nan)
    np.testing.assert_array_equal(predicted_ddiff_m(anchors[:, :dims], dims, xyz, a, b), want_dd)

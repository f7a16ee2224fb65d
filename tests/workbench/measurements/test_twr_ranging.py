"""TWR estimators: clock-drift errors against RADIO.md's first-order formulas, and 40-bit wraps."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from workbench.measurements.ranging import (
    Intervals,
    Scheme,
    tof_asymmetric,
    tof_single_sided,
    tof_symmetric,
    tof_ticks,
    ts_diff_ticks,
    twr_range_m,
)
from workbench.model.constants import C_AIR_M_S, TICK_M, TS_MASK, TS_WRAP
from workbench.model.errors import TwrError

EPS = np.finfo(float).eps


def _exact_intervals(tof_s: Fraction, reply_a_s: Fraction, reply_b_s: Fraction, e_a: Fraction,
                     e_b: Fraction) -> tuple[Fraction, Fraction, Fraction, Fraction]:
    """Return (R_A, D_A, R_B, D_B) in seconds of local clocks, computed exactly.

    True times: POLL leaves the tag at 0, reaches the anchor at T_f; RESP leaves after the
    true reply d_B and reaches the tag at 2 T_f + d_B; FINAL leaves d_A later and reaches
    the anchor T_f after. The tag reads (1 + e_A) of true intervals, the anchor (1 + e_B).
    """
    poll_tx, poll_rx = Fraction(0), tof_s
    resp_tx = poll_rx + reply_b_s
    resp_rx = resp_tx + tof_s
    final_tx = resp_rx + reply_a_s
    final_rx = final_tx + tof_s
    return ((resp_rx - poll_tx) * (1 + e_a), (final_tx - resp_rx) * (1 + e_a),
            (final_rx - resp_tx) * (1 + e_b), (resp_tx - poll_rx) * (1 + e_b))


def _cases(seed: int, n: int) -> list[tuple[Fraction, ...]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        tof = Fraction(float(rng.uniform(1e-9, 1e-7)))  # 0.3 to 30 m
        d_a, d_b = (Fraction(float(v)) for v in rng.uniform(2e-4, 5e-3, 2))
        e_a, e_b = (Fraction(float(v)) for v in rng.uniform(-20e-6, 20e-6, 2))
        out.append((tof, d_a, d_b, e_a, e_b))
    return out


def _err_s(scheme: Scheme, iv: tuple[Fraction, ...], tof: Fraction) -> float:
    ra, da, rb, db = (np.array([float(v)]) for v in iv)
    est = {Scheme.SINGLE: lambda: tof_single_sided(ra, db),
           Scheme.SYMMETRIC: lambda: tof_symmetric(ra, da, rb, db),
           Scheme.ASYMMETRIC: lambda: tof_asymmetric(ra, da, rb, db)}[scheme]()
    return float(est[0]) - float(tof)


# Tolerances: the second-order terms the first-order formulas drop, derived from the exact
# intervals above (d = D / (1 + e) is the true reply time), plus float64 rounding of the
# intervals (a few ulps of the longest, about 5 ms: 1e-18 s, far below every term).
#   ss : exact T_f e_A + d_B (e_A - e_B)/2; dropped (D_B - d_B)(e_A - e_B)/2
#        <= D_B |e_B| |e_A - e_B| / 2 / (1 - |e_B|)
#   sds: exact T_f (e_A + e_B)/2 + (e_A - e_B)(d_B - d_A)/4; RADIO.md drops T_f (e_A + e_B)/2 and
#        (e_A - e_B)((D_B - d_B) - (D_A - d_A))/4
#        <= |e_A - e_B| (D_B |e_B| + D_A |e_A|) / 4 / (1 - e_max)
#   ads: exact T_f ((1 + e_A)(1 + e_B)/(1 + (e_A + e_B)/2) - 1);
#        dropped T_f (e_A - e_B)^2 / 4 / (1 - e_max)
def _first_order_and_tolerance(scheme: Scheme, tof: Fraction, d_a: Fraction, d_b: Fraction,
                               e_a: Fraction, e_b: Fraction) -> tuple[float, float]:
    iv = _exact_intervals(tof, d_a, d_b, e_a, e_b)
    big_da, big_db = float(iv[1]), float(iv[3])
    ea, eb, t = float(e_a), float(e_b), float(tof)
    emax = max(abs(ea), abs(eb))
    rounding = 64 * EPS * float(max(iv))
    if scheme is Scheme.SINGLE:
        tol = big_db * abs(eb) * abs(ea - eb) / 2 / (1 - emax)
        return t * ea + big_db * (ea - eb) / 2, tol + rounding
    if scheme is Scheme.SYMMETRIC:
        tol = t * abs(ea + eb) / 2
        tol += abs(ea - eb) * (big_db * abs(eb) + big_da * abs(ea)) / 4 / (1 - emax)
        return (ea - eb) * (big_db - big_da) / 4, tol + rounding
    return t * (ea + eb) / 2, t * (ea - eb) ** 2 / 4 / (1 - emax) + rounding


@pytest.mark.parametrize("scheme", list(Scheme))
def test_drift_error_of_each_scheme_matches_first_order_formula(scheme: Scheme) -> None:
    for tof, d_a, d_b, e_a, e_b in _cases(seed=6, n=200):
        err = _err_s(scheme, _exact_intervals(tof, d_a, d_b, e_a, e_b), tof)
        first, tol = _first_order_and_tolerance(scheme, tof, d_a, d_b, e_a, e_b)
        assert abs(err - first) <= tol, (scheme, err, first, tol)


def test_first_order_terms_are_far_above_their_tolerance() -> None:
    # Guards the test above against passing vacuously: each formula's term must dominate.
    tof, d_a, d_b = Fraction(2, 10**8), Fraction(3, 10**3), Fraction(1, 10**3)
    e_a, e_b = Fraction(12, 10**6), Fraction(-8, 10**6)
    for scheme in Scheme:
        first, tol = _first_order_and_tolerance(scheme, tof, d_a, d_b, e_a, e_b)
        assert abs(first) > 100 * tol


def test_single_sided_error_is_radio_md_example() -> None:
    # RADIO.md: 1.5 m for D_B = 1 ms and 10 ppm between the clocks.
    tof = Fraction(1, 10**8)
    ms, ppm10 = Fraction(1, 10**3), Fraction(10, 10**6)
    iv = _exact_intervals(tof, ms, ms, ppm10, Fraction(0))
    assert _err_s(Scheme.SINGLE, iv, tof) * C_AIR_M_S == pytest.approx(1.5, rel=0.01)


def test_asymmetric_error_does_not_depend_on_reply_times() -> None:
    tof, e_a, e_b = Fraction(3, 10**8), Fraction(15, 10**6), Fraction(-9, 10**6)
    us = Fraction(1, 10**6)
    errs = [_err_s(Scheme.ASYMMETRIC, _exact_intervals(tof, da * us, db * us, e_a, e_b), tof)
            for da, db in ((200, 5000), (5000, 200), (1000, 1000), (300, 9000))]
    # T_f (e_A + e_B)/2 = 9e-14 s; the spread allowed is the second-order term, 2.4e-18 s.
    assert np.ptp(errs) < 1e-17
    assert errs[0] == pytest.approx(float(tof * (e_a + e_b) / 2), rel=1e-3)


def test_ts_diff_unwraps_modulo_2_to_the_40() -> None:
    later = np.array([5, TS_WRAP - 1, 100])
    earlier = np.array([TS_WRAP - 3, TS_WRAP - 5, 100])
    assert ts_diff_ticks(later, earlier).tolist() == [8, 4, 0]


def test_range_is_unchanged_by_counter_start_values_and_wraps() -> None:
    rng = np.random.default_rng(3)
    n = 500
    tof = rng.integers(100, 3000, n)
    reply = rng.integers(30_000, 300_000, (2, n))
    # Counters start within one exchange of the wrap, so about half the exchanges cross it.
    tag0 = TS_WRAP - rng.integers(1, 700_000, n)
    anc0 = TS_WRAP - rng.integers(1, 700_000, n)
    poll_tx = tag0
    poll_rx = anc0
    resp_tx = anc0 + reply[0]
    resp_rx = tag0 + 2 * tof + reply[0]
    final_tx = resp_rx + reply[1]
    final_rx = resp_tx + 2 * tof + reply[1]
    raw = [v & TS_MASK for v in (poll_tx, resp_rx, final_tx, poll_rx, resp_tx, final_rx)]
    assert (np.array(raw) < TS_WRAP).all()
    wrapped = (final_tx >= TS_WRAP) | (final_rx >= TS_WRAP)
    assert 0.2 < wrapped.mean() < 0.8
    for scheme in Scheme:
        np.testing.assert_allclose(twr_range_m(*raw, scheme=scheme), tof * TICK_M, atol=1e-9)


def test_implausible_interval_gives_nan() -> None:
    # The second exchange's RESP reception is stamped before its POLL: R_A wraps to 2^40 - 10.
    round_a = ts_diff_ticks(np.array([1000, 10]), np.array([0, 20]))
    iv = Intervals(round_a, np.array([500, 500]), np.array([1000, 1000]), np.array([500, 500]))
    out = tof_ticks(iv)
    assert np.isfinite(out[0]) and np.isnan(out[1])


def test_unknown_scheme_is_an_error() -> None:
    iv = Intervals(*(np.array([1]) for _ in range(4)))
    with pytest.raises(TwrError, match="unknown ranging scheme 'xx'"):
        tof_ticks(iv, "xx")


def test_the_calibrate_command_offers_every_scheme() -> None:
    from workbench.cli.calibrate import SCHEMES
    from workbench.measurements.ranging import Scheme

    assert sorted(SCHEMES) == sorted(s.value for s in Scheme)

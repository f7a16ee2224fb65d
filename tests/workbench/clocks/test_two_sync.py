"""The two-SYNC clock model: the corrected algebra, by hand, and its noise."""

from __future__ import annotations

import numpy as np
import pytest
from clock_synth import make_clocks

from workbench.clocks.base import ClockParams, ClockStatus, SyncTable
from workbench.clocks.registry import ClockModel, estimate_clocks
from workbench.clocks.two_sync import two_sync_times
from workbench.model.constants import TICK_S


def _table(t_tx: list[float], rx: list[float], zeta: float) -> SyncTable:
    return SyncTable(
        ("A",),
        np.array(t_tx, float),
        np.array(rx, float)[:, None],
        np.array([zeta]),
        np.arange(len(t_tx), dtype=np.int64),
    )


def test_two_sync_matches_a_hand_computed_case() -> None:
    # Sync node sends at 100 and 300; zeta = 10, so anchor A hears them at sync times
    # 110 and 310. A's clock reads 3 + 1.5 * sync time: 168 and 468, so m = 300 / 200 = 1.5.
    # A reception at local 618 happened at sync time (618 - 3) / 1.5 = 410, and the formula
    # gives 300 + 10 + (618 - 468) / 1.5 = 410.
    t_hat, j, a = two_sync_times(
        np.array([100.0, 300.0]), np.array([168.0, 468.0]), 10.0, np.array([618.0])
    )
    assert t_hat[0] == pytest.approx(410.0, abs=1e-9)
    assert j[0] == 1
    assert a[0] == pytest.approx(150.0 / 300.0)


def test_paper_form_with_zeta_inside_the_division_is_off_by_zeta_times_one_minus_one_over_m() -> (
    None
):
    # The paper's eq. (3): (t_T - t_S,k + zeta) / m + t_S = (618 - 468 + 10) / 1.5 + 300 = 406.67,
    # 3.33 = zeta (1 - 1/m) short of the true 410.
    t_hat, _, _ = two_sync_times(
        np.array([100.0, 300.0]), np.array([168.0, 468.0]), 10.0, np.array([618.0])
    )
    paper = (618.0 - 468.0 + 10.0) / 1.5 + 300.0
    assert t_hat[0] - paper == pytest.approx(10.0 * (1 - 1 / 1.5), abs=1e-9)


def test_two_sync_uses_the_last_two_syncs_before_each_reception() -> None:
    # A's rate changes from 1.5 to 2.0 after SYNC 2; a reception after SYNC 3 must use m = 2.
    # Sync times of arrival 110, 310, 510 -> local 168, 468, 868 (468 + 2 * 200).
    t_hat, j, _ = two_sync_times(
        np.array([100.0, 300.0, 500.0]),
        np.array([168.0, 468.0, 868.0]),
        10.0,
        np.array([500.0, 1068.0]),
    )
    assert j.tolist() == [1, 2]
    assert t_hat[0] == pytest.approx(310.0 + 32.0 / 1.5)
    assert t_hat[1] == pytest.approx(510.0 + 200.0 / 2.0)


def test_two_sync_realistic_numbers_recover_the_sync_time_to_float_precision() -> None:
    # 20 ppm fast anchor, 20 ns flight, SYNCs 100 ms apart, reception 99 ms after the last.
    tick_per_s = 1.0 / TICK_S
    zeta = 20e-9 * tick_per_s
    skew = 20e-6
    t_tx = np.array([0.0, 0.1, 0.2]) * tick_per_s
    rx = 123456.0 + (t_tx + zeta) * (1 + skew)
    truth = 0.2 * tick_per_s + zeta + 0.099 * tick_per_s
    q = 123456.0 + truth * (1 + skew)
    t_hat, _, _ = two_sync_times(t_tx, rx, zeta, np.array([q]))
    assert abs(t_hat[0] - truth) < 1e-3  # ticks: only float rounding remains


def test_two_sync_status_not_ready_before_two_syncs_and_stale_after_the_limit() -> None:
    table = _table([0.0, 1000.0, 2000.0], [10.0, 1010.0, 2010.0], 0.0)
    params = ClockParams(max_extrapolation_s=5000 * TICK_S)
    query = np.array([[5.0], [500.0], [1500.0], [2500.0], [9000.0], [np.nan]])
    est = estimate_clocks(ClockModel.TWO_SYNC, table, query, params)
    assert est.status[:, 0].tolist() == [
        ClockStatus.NOT_READY,
        ClockStatus.NOT_READY,
        ClockStatus.OK,
        ClockStatus.OK,
        ClockStatus.STALE,
        ClockStatus.NO_RECEPTION,
    ]
    assert est.t_sync_ticks[3, 0] == pytest.approx(2490.0)


def test_two_sync_variance_matches_its_errors_on_noise_only_clocks() -> None:
    # Clocks without oscillator noise and TX stamps with the same 150 ps noise as RX stamps:
    # the model variance R ((1 + a)^2 + a^2) (R = 2 sigma^2) is then exact, and the query's own
    # RX noise adds sigma^2. The mean of err^2 / var is 1 within 4 standard errors; the three
    # anchors share the SYNC TX noise, so only the 1500 SYNC rows count as independent:
    # standard error sqrt(2 / 1500) = 3.7 %.
    s = make_clocks(11, n_sync=1500, h0=0.0, hm2=0.0)
    params = ClockParams(h0=0.0, hm2=0.0)
    est = estimate_clocks(ClockModel.TWO_SYNC, s.syncs, s.query_ticks, params)
    ok = est.status == ClockStatus.OK
    err = (est.t_sync_ticks - s.truth_ticks)[ok]
    ratio = np.mean(err**2 / (est.var_ticks2[ok] + params.rx_var_ticks2))
    assert abs(ratio - 1.0) < 4 * np.sqrt(2 / len(s.truth_ticks))

"""DS-TWR exchange assembly from rx/tx tables: matching, seq wrap, lost and repeated lines."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tests.support.twr_synth import TwrWorld, generate, static
from workbench.epochs.exchanges import assemble_exchanges, exchange_ranges
from workbench.model.constants import TICK_M
from workbench.model.errors import TwrError

ROOM = {"A1": (5.2, 4.3, 0.0), "A2": (0.0, 0.0, 0.0), "A3": (0.0, 4.3, 0.0)}
SKEWS = {"T1": 14.0, "A1": -9.0, "A2": 3.5, "A3": -17.0}


def _true_range(tables, ranges: pd.DataFrame) -> np.ndarray:
    pos = np.array([ROOM[a] for a in ranges["anchor"].astype(str)])
    truth = tables.truth.set_index("t_ns")
    # a range's t_ns is its FINAL's host time, the generator's truth time of that exchange
    xyz = truth.loc[ranges["t_ns"].to_numpy(), ["x_m", "y_m", "z_m"]].to_numpy()
    return np.linalg.norm(xyz - pos, axis=1)


def test_noise_free_exchanges_give_true_ranges_within_tick_rounding() -> None:
    world = TwrWorld(anchors=ROOM, skew_ppm=SKEWS)
    tables = generate(world, static((2.0, 2.0, 0.0)), n_rounds=400, seed=11)
    ex = assemble_exchanges(tables.rx, tables.tx)
    assert len(ex) == 3 * 400  # 1200 exchanges: the 8-bit seq wrapped four times
    ranges = exchange_ranges(ex)
    # Each of the six stamps is rounded to a tick (error <= 1/2 tick), so each interval is
    # within 1 tick; the asymmetric estimator weighs x = R_A - D_B and y = R_B - D_A by about
    # 1/4 each (equal reply times), x and y within 2 ticks: |error| <= 1 tick. Drift adds
    # T_f (e_A + e_B)/2 < 1e-6 m.
    err = ranges["range_m"].to_numpy() - _true_range(tables, ranges)
    assert np.abs(err).max() <= TICK_M + 1e-6
    assert set(ranges.columns) >= {"t_ns", "tag", "anchor", "range_m", "var_m2"}


def test_single_sided_range_shows_the_clock_drift_the_double_sided_removes() -> None:
    world = TwrWorld(anchors=ROOM, skew_ppm={"T1": 10.0, "A1": 0.0, "A2": 0.0, "A3": 0.0},
                     reply_b_s=1e-3)
    tables = generate(world, static((2.0, 2.0, 0.0)), n_rounds=20, seed=2)
    ex = assemble_exchanges(tables.rx, tables.tx)
    true_m = _true_range(tables, exchange_ranges(ex))
    ss = exchange_ranges(ex, scheme="ss")["range_m"].to_numpy() - true_m
    # RADIO.md: D_B (e_A - e_B) / 2 = 1.5 m for 1 ms and 10 ppm (plus T_f e_A, micrometres).
    np.testing.assert_allclose(ss, 1e-3 * 10e-6 / 2 * 299_702_547.0, atol=2 * TICK_M)


def test_lost_lines_drop_only_their_exchanges() -> None:
    world = TwrWorld(anchors=ROOM, skew_ppm=SKEWS, loss=0.1)
    tables = generate(world, static((1.0, 3.0, 0.0)), n_rounds=300, seed=5)
    ex = assemble_exchanges(tables.rx, tables.tx)
    # Each line is kept with probability 0.9, so an exchange survives with 0.729: 656 of 900
    # expected, binomial sd 13.
    assert abs(len(ex) - 0.729 * 900) < 5 * 13
    err = exchange_ranges(ex)["range_m"].to_numpy() - _true_range(tables, exchange_ranges(ex))
    assert np.abs(err).max() <= TICK_M + 1e-6  # no exchange matched to another's lines


def test_repeated_lines_do_not_repeat_exchanges() -> None:
    tables = generate(TwrWorld(anchors=ROOM), static((2.0, 1.0, 0.0)), n_rounds=10, seed=1)
    rx = pd.concat([tables.rx, tables.rx.iloc[::3]]).sort_values("t_ns", kind="stable")
    tx = pd.concat([tables.tx, tables.tx.iloc[::2]]).sort_values("t_ns", kind="stable")
    assert len(assemble_exchanges(rx, tx)) == 30


def test_final_without_tag_times_is_dropped() -> None:
    tables = generate(TwrWorld(anchors=ROOM), static((2.0, 1.0, 0.0)), n_rounds=5, seed=1)
    rx = tables.rx.copy()
    first_final = np.flatnonzero(rx["frame"].astype(str) == "FINAL")[0]
    rx.loc[first_final, "resp_rx_ts"] = -1
    assert len(assemble_exchanges(rx, tables.tx)) == 14


def test_a_final_too_long_after_its_poll_is_not_matched() -> None:
    tables = generate(TwrWorld(anchors=ROOM), static((2.0, 1.0, 0.0)), n_rounds=5, seed=1)
    assert len(assemble_exchanges(tables.rx, tables.tx, max_exchange_ns=100_000)) == 0


def test_missing_columns_are_named() -> None:
    tables = generate(TwrWorld(anchors=ROOM), static((2.0, 1.0, 0.0)), n_rounds=2, seed=1)
    with pytest.raises(TwrError, match="rx table lacks column.*final_tx_ts"):
        assemble_exchanges(tables.rx.drop(columns=["final_tx_ts"]), tables.tx)


def test_bad_sigma_is_refused() -> None:
    tables = generate(TwrWorld(anchors=ROOM), static((2.0, 1.0, 0.0)), n_rounds=2, seed=1)
    ex = assemble_exchanges(tables.rx, tables.tx)
    with pytest.raises(TwrError, match="sigma_m must be a positive"):
        exchange_ranges(ex, sigma_m=0.0)

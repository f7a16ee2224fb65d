"""The Bitcraze LPS clock-ratio estimator: accept-and-blend, the leaky bucket, and mapping."""

from __future__ import annotations

import numpy as np
import pytest
from clock_synth import make_clocks

from workbench.clocks.base import ClockParams, ClockStatus
from workbench.clocks.lps import lps_ratios
from workbench.clocks.registry import ClockModel, estimate_clocks


def test_lps_ratio_sequence_by_hand() -> None:
    c = 1 + np.array([1e-6, 1.01e-6, 2e-6, 2e-6, 2.00001e-6, 100e-6, 100e-6])
    ratio, ok = lps_ratios(c, np.ones(len(c)), ClockParams())
    assert ratio[0] == c[0] and not ok[0]  # no estimate yet: the first plausible one is taken
    assert ratio[1] == pytest.approx(0.1 * c[0] + 0.9 * c[1], abs=1e-15) and ok[1]  # 0.01 ppm
    assert ratio[2] == ratio[1] and not ok[2]  # 1 ppm off: drains the bucket (1 -> 0)
    assert ratio[3] == c[3] and not ok[3]  # bucket empty: replaced outright
    assert ratio[4] == pytest.approx(0.1 * c[3] + 0.9 * c[4], abs=1e-15) and ok[4]
    assert ratio[5] == ratio[4] and ratio[6] == ratio[4]  # 100 ppm: implausible, never taken


def test_lps_bucket_holds_four_disagreements() -> None:
    good = 1 + 5e-6
    c = np.array([good] * 6 + [good + 1e-6] * 5)
    ratio, ok = lps_ratios(c, np.ones(len(c)), ClockParams())
    assert ok[1:6].all()  # the bucket fills to its maximum of 4
    assert (ratio[6:10] == ratio[5]).all()  # four disagreeing candidates drain it
    assert ratio[10] == c[10]  # the fifth resets the estimate


def test_lps_maps_noise_free_clocks_exactly() -> None:
    s = make_clocks(14, n_sync=40, h0=0.0, hm2=0.0, sigma_ts_ps=0.0)
    est = estimate_clocks(ClockModel.LPS, s.syncs, s.query_ticks, ClockParams())
    ok = est.status == ClockStatus.OK
    assert ok[2:].all()
    # the generator works in float seconds (ulp 7e-15 s = 5e-4 ticks at 40 s); a ratio from one
    # SYNC pair extrapolated over a whole interval amplifies that about tenfold: 0.01 ticks
    assert np.max(np.abs(est.t_sync_ticks - s.truth_ticks)[ok]) < 1e-2


def test_lps_refuses_receptions_after_an_unaccepted_update() -> None:
    s = make_clocks(15, n_sync=40, h0=0.0, hm2=0.0, sigma_ts_ps=0.0)
    rx = s.syncs.rx_ticks.copy()
    rx[20:, 0] += 2e5  # a 3 us jump of anchor A0 at SYNC 20: that candidate is rejected
    syncs = type(s.syncs)(s.syncs.anchors, s.syncs.t_tx_ticks, rx, s.syncs.zeta_ticks, s.syncs.t_ns)
    est = estimate_clocks(ClockModel.LPS, syncs, s.query_ticks, ClockParams())
    assert est.status[20, 0] == ClockStatus.UNRELIABLE
    assert est.status[20, 1] == ClockStatus.OK
    relaxed = estimate_clocks(
        ClockModel.LPS, syncs, s.query_ticks, ClockParams(lps_require_reliable=False)
    )
    assert relaxed.status[20, 0] == ClockStatus.OK

"""The RTS-smoothed clock: equal to filterpy's smoother, exact on ideal clocks, and as good
500 ms after a SYNC as 100 ms after when the next SYNC follows closely."""

from __future__ import annotations

import numpy as np
import pytest
from clock_synth import make_clocks

from workbench.clocks.base import ClockParams, ClockStatus, KfBackend, NoiseSource
from workbench.clocks.kf import run_filter
from workbench.clocks.registry import ClockModel, estimate_clocks
from workbench.clocks.rts import smooth


def test_numpy_smoother_equals_filterpy_rts_smoother() -> None:
    s = make_clocks(8, n_sync=150, miss_prob=0.1)
    hist = run_filter(s.syncs, ClockParams())
    xa, pa = smooth(s.syncs, hist, ClockParams())
    xb, pb = smooth(s.syncs, hist, ClockParams(backend=KfBackend.FILTERPY))
    rows = hist.n_meas > 1  # filterpy's plain covariance form loses digits at the start row
    np.testing.assert_allclose(xa[rows][:, 0], xb[rows][:, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(xa[rows][:, 1], xb[rows][:, 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(pa[rows][:, 0, 0], pb[rows][:, 0, 0], rtol=1e-6)


def test_rts_maps_noise_free_clocks_exactly() -> None:
    s = make_clocks(9, n_sync=60, h0=0.0, hm2=0.0, sigma_ts_ps=0.0)
    est = estimate_clocks(
        ClockModel.RTS,
        s.syncs,
        s.query_ticks,
        ClockParams(noise=NoiseSource.MANUAL, h0=1e-24, hm2=1e-26),
    )
    ok = est.status == ClockStatus.OK
    assert ok[5:].all()
    # the generator works in float seconds (ulp 7e-15 s = 5e-4 ticks at 40 s); a ratio from one
    # SYNC pair extrapolated over a whole interval amplifies that about tenfold: 0.01 ticks
    assert np.max(np.abs(est.t_sync_ticks - s.truth_ticks)[ok]) < 1e-2


def _rms(model: ClockModel, interval_s: float) -> tuple[float, float]:
    """Return (RMS error, RMS predicted sigma incl. the query's RX noise), ticks."""
    s = make_clocks(12, n_sync=800, interval_s=interval_s, query_delay_s=interval_s - 0.001)
    params = ClockParams(noise=NoiseSource.TCXO)  # against sync-node time: the pair's model
    est = estimate_clocks(model, s.syncs, s.query_ticks, params)
    ok = est.status == ClockStatus.OK
    ok[:20] = ok[-2:] = False
    err = (est.t_sync_ticks - s.truth_ticks)[ok]
    pred = est.var_ticks2[ok] + params.rx_var_ticks2
    return float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(pred)))


def test_rts_holds_accuracy_when_the_sync_interval_grows() -> None:
    # 1 ms before the next SYNC the smoothed clock is pinned by that SYNC whatever the interval;
    # only the averaging over neighbouring SYNCs weakens as the oscillators wander more between
    # them. The smoother predicts its own error (800 rows: the RMS ratio's standard error is
    # 2.5 %, allow 4), so the growth from 100 to 500 ms must be what it predicts (+-10 %), and
    # small next to the causal filter's, which extrapolates the whole interval.
    rms_100, pred_100 = _rms(ClockModel.RTS, 0.1)
    rms_500, pred_500 = _rms(ClockModel.RTS, 0.5)
    assert rms_100 / pred_100 == pytest.approx(1.0, abs=0.1)
    assert rms_500 / pred_500 == pytest.approx(1.0, abs=0.1)
    assert rms_500 / rms_100 == pytest.approx(pred_500 / pred_100, rel=0.1)
    assert rms_500 / rms_100 < 1.3
    kf_100, _ = _rms(ClockModel.KF, 0.1)
    kf_500, _ = _rms(ClockModel.KF, 0.5)
    assert kf_500 / kf_100 > 1.8


def test_rts_beats_the_causal_filter() -> None:
    s = make_clocks(13, n_sync=600, interval_s=0.3, query_delay_s=0.299)
    errs = {}
    for model in (ClockModel.KF, ClockModel.RTS):
        est = estimate_clocks(model, s.syncs, s.query_ticks, ClockParams())
        ok = est.status == ClockStatus.OK
        ok[:20] = False
        errs[model] = np.sqrt(np.mean((est.t_sync_ticks - s.truth_ticks)[ok] ** 2))
    assert errs[ClockModel.RTS] < 0.7 * errs[ClockModel.KF]

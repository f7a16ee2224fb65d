"""The Kalman clock: equal to filterpy, calibrated against its own noise model, causal, and
better than the two-SYNC model on drifting TCXO clocks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from clock_synth import make_clocks

from workbench.clocks.base import ClockParams, ClockStatus, KfBackend, NoiseSource
from workbench.clocks.kf import run_filter
from workbench.clocks.registry import ClockModel, estimate_clocks


def _rms_and_predicted(model: ClockModel, seed: int, **kw: float) -> tuple[float, float]:
    """Return (RMS error, RMS predicted sigma incl. the query's RX noise), ticks.

    The error is against the sync node's own time, its wander included, so the filter runs
    on the generator's model for the anchor-sync pair (the preset; "auto" models only the
    anchor's own part, which is what a TDoA sees: tests/workbench/clocks/test_noise.py).
    """
    s = make_clocks(seed, **kw)
    params = ClockParams(noise=NoiseSource.TCXO)
    est = estimate_clocks(model, s.syncs, s.query_ticks, params)
    ok = est.status == ClockStatus.OK
    ok[:20] = False  # leave out the filter's start-up
    err = (est.t_sync_ticks - s.truth_ticks)[ok]
    pred = est.var_ticks2[ok] + params.rx_var_ticks2
    return float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(pred)))


def test_numpy_filter_equals_filterpy_filter() -> None:
    s = make_clocks(3, n_sync=100, miss_prob=0.15)
    a = run_filter(s.syncs, ClockParams())
    b = run_filter(s.syncs, ClockParams(backend=KfBackend.FILTERPY))
    started = a.n_meas > 0
    np.testing.assert_array_equal(a.n_meas, b.n_meas)
    # offsets are ~1e2 ticks and skews ~1e-9 after start-up: compare each on its own scale
    np.testing.assert_allclose(a.x_post[started][:, 0], b.x_post[started][:, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.x_post[started][:, 1], b.x_post[started][:, 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.p_post[started], b.p_post[started], rtol=1e-7, atol=1e-20)
    np.testing.assert_allclose(a.innov_ticks, b.innov_ticks, rtol=0, atol=1e-6)


def test_numpy_filter_equals_filterpy_for_an_anchor_that_starts_late() -> None:
    # anchor 1 is heard from SYNC 40 on (a late power-up): its filter starts there, and
    # every prior (the smoother's input) and posterior after that equals filterpy's
    s = make_clocks(5, n_sync=120, miss_prob=0.1)
    rx = s.syncs.rx_ticks.copy()
    rx[:40, 1] = np.nan
    syncs = replace(s.syncs, rx_ticks=rx)
    a = run_filter(syncs, ClockParams())
    b = run_filter(syncs, ClockParams(backend=KfBackend.FILTERPY))
    np.testing.assert_array_equal(a.n_meas, b.n_meas)
    assert a.n_meas[39, 1] == 0 and a.n_meas[40, 1] == 1
    rows = np.arange(len(rx))[:, None]
    after = rows > np.argmax(a.n_meas > 0, axis=0)[None, :]  # past each anchor's first SYNC
    for got, want in ((a.x_prior, b.x_prior), (a.x_post, b.x_post)):
        np.testing.assert_allclose(got[after][:, 0], want[after][:, 0], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got[after][:, 1], want[after][:, 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.p_prior[after], b.p_prior[after], rtol=1e-7, atol=1e-20)
    np.testing.assert_allclose(a.p_post[after], b.p_post[after], rtol=1e-7, atol=1e-20)


def test_kf_mapped_times_equal_between_backends() -> None:
    s = make_clocks(4, n_sync=120, miss_prob=0.1)
    a = estimate_clocks(ClockModel.KF, s.syncs, s.query_ticks, ClockParams())
    b = estimate_clocks(
        ClockModel.KF, s.syncs, s.query_ticks, ClockParams(backend=KfBackend.FILTERPY)
    )
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_allclose(a.t_sync_ticks, b.t_sync_ticks, rtol=0, atol=1e-6)


@pytest.mark.parametrize("interval_s", [0.1, 0.5])
def test_kf_errors_match_its_predicted_variance_on_tcxo_clocks(interval_s: float) -> None:
    # The generator's oscillators follow the filter's model exactly (white FM h0 and random-walk
    # FM h-2 on both the anchor and the sync node, 150 ps stamps), so E[err^2] = var + sigma_rx^2.
    # 1000 SYNC rows: the RMS ratio's standard error is about sqrt(1 / (2 * 1000)) = 2.2 %;
    # allow 4 of them.
    rms, pred = _rms_and_predicted(
        ClockModel.KF, 21, n_sync=1000, interval_s=interval_s, query_delay_s=interval_s - 0.001
    )
    assert rms / pred == pytest.approx(1.0, abs=4 * np.sqrt(1 / 2000))


def test_kf_beats_two_sync_by_what_their_variances_predict() -> None:
    # Both models predict their own error; the KF averages many SYNCs where the two-SYNC model
    # extrapolates a single pair. The measured RMS ratio must match the predicted one within
    # 10 % (two 2.2 % standard errors, 4 sigma) and be clearly below 1.
    kw = dict(n_sync=1000, interval_s=0.1, query_delay_s=0.099)
    kf_rms, kf_pred = _rms_and_predicted(ClockModel.KF, 31, **kw)
    ts_rms, ts_pred = _rms_and_predicted(ClockModel.TWO_SYNC, 31, **kw)
    assert kf_rms / ts_rms == pytest.approx(kf_pred / ts_pred, rel=0.10)
    assert kf_rms < 0.7 * ts_rms


def test_kf_beats_two_sync_on_a_thermally_drifting_clock() -> None:
    # A temperature ramp of 0.5 degC/min at 0.2 ppm/degC drifts every anchor's rate by
    # 0.0017 ppm/s, on top of the TCXO noise: the KF still wins.
    kw = dict(n_sync=1000, interval_s=0.1, query_delay_s=0.099, drift_ppm_per_s=0.0017)
    kf_rms, _ = _rms_and_predicted(ClockModel.KF, 41, **kw)
    ts_rms, _ = _rms_and_predicted(ClockModel.TWO_SYNC, 41, **kw)
    assert kf_rms < 0.85 * ts_rms


def test_kf_is_causal_later_syncs_do_not_change_earlier_mappings() -> None:
    # with fixed noise: "auto" identifies the oscillators from the whole log before filtering
    s = make_clocks(5, n_sync=200)
    full = estimate_clocks(
        ClockModel.KF, s.syncs, s.query_ticks, ClockParams(noise=NoiseSource.TCXO)
    )
    cut = 120  # queries 0..119 come before SYNC 120
    head = replace(
        s.syncs,
        t_tx_ticks=s.syncs.t_tx_ticks[:cut],
        rx_ticks=s.syncs.rx_ticks[:cut],
        t_ns=s.syncs.t_ns[:cut],
    )
    part = estimate_clocks(
        ClockModel.KF, head, s.query_ticks[:cut], ClockParams(noise=NoiseSource.TCXO)
    )
    np.testing.assert_array_equal(full.t_sync_ticks[:cut], part.t_sync_ticks)


def test_kf_trace_has_one_row_per_received_sync_with_sigma_bands() -> None:
    s = make_clocks(6, n_sync=100, miss_prob=0.2)
    est = estimate_clocks(ClockModel.KF, s.syncs, s.query_ticks, ClockParams())
    tr = est.trace
    assert len(tr) == int((~np.isnan(s.syncs.rx_ticks)).sum())
    assert {"skew_ppm", "offset_resid_ns", "sigma_offset_ns", "innovation_ns"} <= set(tr.columns)
    late = tr.groupby("anchor", observed=True).tail(50)
    # the generator's skews are 12, -7.5 and 3.25 ppm plus the sync node's -4 ppm
    true = {"A0": 12.0, "A1": -7.5, "A2": 3.25}
    for anchor, rows in late.groupby("anchor", observed=True):
        rel = (1 + true[str(anchor)] * 1e-6) / (1 - 4e-6) - 1
        assert rows["skew_ppm"].mean() == pytest.approx(rel * 1e6, abs=0.01)

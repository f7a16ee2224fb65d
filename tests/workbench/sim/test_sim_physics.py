"""Simulated physics against geometric truth: TDoA, DS-TWR, clock skew, 40-bit wraps.

Error budget with every noise source off (``radio.ideal = true``): only the
rounding of RX timestamps to the 15.65 ps tick remains (TX stamps are exact:
the world sends a frame when the sender's counter reads its TX_STAMP).

* TDoA, two-SYNC model t_hat = t_S,i + zeta + (t_T - t_S,k,i) / m: t_T and
  t_S,k,i are each off by <= 0.5 tick; m's numerator by <= 1 tick over an
  interval Delta, which moves (t_T - t_S,k,i) / m by <= 1 tick because the
  RANGE comes less than Delta after the SYNC. So <= 2 ticks per anchor and
  <= 4 ticks (18.8 mm) per anchor pair and frame. The rounding errors are
  zero-mean, so the mean over hundreds of frames equals the geometry to 1 mm.
* DS-TWR (asymmetric estimator): three rounded RX stamps enter R_A, R_B, D_A,
  D_B with weights ~1/2, so one range is off by <= 1.5 ticks (7 mm); the mean
  over many exchanges is within 1 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from simcheck import (
    ANCHORS,
    TAG_POS_M,
    events,
    geometric_ddiff_m,
    paper_text,
    two_sync_epochs,
    twr_ranges,
    unwrap,
)

from workbench.model.constants import C_AIR_M_S, TICK_M, TICK_S, TS_WRAP
from workbench.model.events import Frame, Rx
from workbench.sim.scenario import parse_scenario
from workbench.sim.world import simulate

TDOA_FRAME_BOUND_M = 4 * TICK_M
TWR_FRAME_BOUND_M = 1.5 * TICK_M
MEAN_TOL_M = 1e-3


def _tdoa_errors(world, anchors=ANCHORS, pos=TAG_POS_M) -> np.ndarray:
    ep = two_sync_epochs(world, anchors, "S0")
    assert len(ep.keys) > 50
    measured = (ep.t_sync_ticks[:, 1:] - ep.t_sync_ticks[:, :1]) * TICK_S * C_AIR_M_S
    return measured - geometric_ddiff_m(world, anchors, pos)


@pytest.mark.parametrize("interval_ms", [100, 500])
def test_periodic_tdoa_with_noise_off_equals_geometry(interval_ms: int) -> None:
    text = paper_text(
        f'kind = "tdoa-periodic"\nsync_interval_ms = {interval_ms}\n'
        f"range_delay_ms = {interval_ms - 1}",
        duration_s=interval_ms * 0.4,
    )
    err = _tdoa_errors(simulate(parse_scenario(text)))
    assert np.abs(err).max() <= TDOA_FRAME_BOUND_M
    assert np.abs(err.mean(axis=0)).max() < MEAN_TOL_M


def test_forward_tdoa_with_noise_off_equals_geometry() -> None:
    text = paper_text('kind = "tdoa-forward"\nrate_hz = 20', duration_s=15.0)
    world = simulate(parse_scenario(text))
    req = [e for e in events(world, "S0") if isinstance(e, Rx) and e.frame is Frame.REQ]
    assert len(req) == 15 * 20  # no loss with noise off: every REQ is heard
    err = _tdoa_errors(world)
    assert np.abs(err).max() <= TDOA_FRAME_BOUND_M
    assert np.abs(err.mean(axis=0)).max() < MEAN_TOL_M


def test_moving_tag_tdoa_matches_truth_at_transmission() -> None:
    tags = (
        '[[tag]]\nid = "T1"\ntrajectory = "circle"\ncenter_m = [2.6, 2.15]\n'
        "radius_m = 1.5\nperiod_s = 7.0\n"
    )
    text = paper_text(
        'kind = "tdoa-periodic"\nsync_interval_ms = 50\nrange_delay_ms = 10',
        tags=tags,
        duration_s=14.0,
    )
    world = simulate(parse_scenario(text))
    ep = two_sync_epochs(world, ANCHORS, "S0")
    st = next(s for s in world.stages if s.frame is Frame.RANGE)
    sent_t = st.tx_t_s[world.outcome.sent[1]]
    # The RANGE goes out range_delay after SYNC i; truth rows exist at each transmission.
    truth_t = (world.truth.t_ns - world.scenario.host.start_ns) * 1e-9
    assert np.isin(np.rint(sent_t * 1e9), np.rint(truth_t * 1e9)).all()
    pos = world.scenario.tags[0].trajectory.positions_m(np.sort(sent_t))
    measured = (ep.t_sync_ticks[:, 1:] - ep.t_sync_ticks[:, :1]) * TICK_S * C_AIR_M_S
    a = world.scenario.survey.positions(ANCHORS)
    d = np.linalg.norm(pos[:, None, :] - a[None], axis=2)
    assert len(measured) == len(pos) - 1  # the first RANGE has only one SYNC before it
    err = measured - (d[1:, 1:] - d[1:, :1])
    assert np.abs(err).max() <= TDOA_FRAME_BOUND_M


def test_ds_twr_with_noise_off_equals_geometric_range() -> None:
    text = paper_text('kind = "twr"\nrate_hz = 30', duration_s=20.0)
    world = simulate(parse_scenario(text))
    for a in ANCHORS:
        _, r = twr_ranges(world, a)
        true_m = np.linalg.norm(np.array(world.scenario.survey.node(a).position_m) - TAG_POS_M)
        assert len(r) == 200  # 600 exchanges round robin over 3 anchors, none lost
        assert np.abs(r - true_m).max() <= TWR_FRAME_BOUND_M
        assert abs(np.mean(r - true_m)) < MEAN_TOL_M


def test_skew_from_two_syncs_equals_configured_offsets() -> None:
    offsets = {"S0": -4.0, "A1": 7.5, "A2": -12.25, "A3": 0.8}
    table = "\n".join(f"{k} = {v}" for k, v in offsets.items())
    text = paper_text(
        'kind = "tdoa-periodic"\nsync_interval_ms = 100\nrange_delay_ms = 99',
        radio=f"ideal = true\ntimestamp_noise_ps = 150\n[radio.clock.offsets_ppm]\n{table}",
        duration_s=30.0,
    )
    ep = two_sync_epochs(simulate(parse_scenario(text)), ANCHORS, "S0")
    expected = np.array([(1 + offsets[a] * 1e-6) / (1 + offsets["S0"] * 1e-6) for a in ANCHORS])
    err = ep.skew - expected
    # m = (two RX stamps at the anchor) / (two exact TX stamps): each RX stamp carries
    # N(0, 150 ps) plus uniform rounding (tick / sqrt 12), so
    # sigma_m = sqrt(2 (150 ps)^2 + 2 tick^2 / 12) / 0.1 s = 2.1e-9 (0.0021 ppm).
    sigma = np.sqrt(2 * 150e-12**2 + 2 * TICK_S**2 / 12) / 0.1
    assert np.abs(err).max() < 5 * sigma  # ~900 estimates: P(any beyond 5 sigma) ~ 5e-4
    # The scatter itself is the configured noise: with ~300 estimates per anchor the
    # sample std is within +-20 % of sigma far beyond 4 standard errors (4 x 4 %).
    assert np.all(np.abs(err.std(axis=0) / sigma - 1) < 0.2)


def test_counters_wrap_in_a_long_session_and_unwrapping_recovers_geometry() -> None:
    text = paper_text(
        'kind = "tdoa-periodic"\nsync_interval_ms = 100\nrange_delay_ms = 60', duration_s=40.0
    )
    world = simulate(parse_scenario(text))
    for a in ANCHORS:
        ts = np.array([e.ts for e in events(world, a)])
        wraps = np.count_nonzero(np.diff(ts) < 0)
        assert wraps == pytest.approx(40.0 / (TS_WRAP * TICK_S), abs=1)  # 2.3 wraps expected
        assert np.all(np.diff(unwrap(ts)) > 0)
    err = _tdoa_errors(world)
    assert len(err) > 390
    assert np.abs(err).max() <= TDOA_FRAME_BOUND_M

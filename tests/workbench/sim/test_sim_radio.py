"""Radio model: antenna-delay errors, power-dependent bias, NLOS, loss, CFO, temperature.

DS-TWR error budget (derivation): with reported RX = arrival + e_rx and on-air
TX = stamp + e_tx per unit, R_A - D_B = R_B - D_A = 2 tof + S where
S = e_tx,A + e_rx,A + e_tx,T + e_rx,T, and the asymmetric estimator returns
exactly tof + S / 2. A reception bias b (power bias, NLOS) acts like e_rx on
every reception of the exchange, so it adds b to the range. Tick rounding
then leaves a zero-mean error: the mean over 100+ exchanges is within 1 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from simcheck import ANCHORS, TAG_POS_M, events, paper_text, twr_ranges

from workbench.gateway.codec import parse_line
from workbench.model.constants import TICK_M
from workbench.model.events import Frame, Heartbeat, Rx, Tx
from workbench.sim.channel import range_bias_m
from workbench.sim.nlos import crosses_box, crosses_prism
from workbench.sim.scenario import parse_scenario
from workbench.sim.world import simulate

TWR = 'kind = "twr"\nrate_hz = 30'
MEAN_TOL_M = 1e-3


def _distance_m(world, anchor: str) -> float:
    return float(
        np.linalg.norm(np.array(world.scenario.survey.node(anchor).position_m) - TAG_POS_M)
    )


def _rxp_los(d_m: float) -> float:
    return -77.0 - 20.0 * np.log10(d_m / 5.0)


def test_range_bias_follows_aps011_table_and_clips() -> None:
    got = range_bias_m(np.array([-100.0, -93.0, -85.0, -77.0, -69.0, -61.0, -50.0]))
    assert np.allclose(got, [0.081, 0.081, 0.0405, 0.0, -0.055, -0.110, -0.110])


def test_antenna_delay_errors_bias_twr_by_half_their_sum() -> None:
    world = simulate(
        parse_scenario(paper_text(TWR, radio="ideal = true\nant_delay_spread_ticks = 30"))
    )
    tag = world.unit("T1")
    for a in ANCHORS:
        u = world.unit(a)
        _, r = twr_ranges(world, a)
        s = u.tx_err_ticks + u.rx_err_ticks + tag.tx_err_ticks + tag.rx_err_ticks
        assert abs(s) > 1.0  # the draw must matter for the test to mean something
        assert abs(np.mean(r - _distance_m(world, a)) - s / 2 * TICK_M) < MEAN_TOL_M


def test_power_dependent_bias_on_twr_ranges() -> None:
    world = simulate(parse_scenario(paper_text(TWR, radio="ideal = true\nrange_bias = true")))
    for a in ANCHORS:
        d = _distance_m(world, a)
        _, r = twr_ranges(world, a)
        expected = float(range_bias_m(np.array([_rxp_los(d)]))[0])
        assert abs(np.mean(r - d) - expected) < MEAN_TOL_M


def test_nlos_box_adds_positive_bias_loss_and_a_wide_first_path_gap() -> None:
    wall = "[[radio.nlos]]\nmin_m = [2.0, 2.5, -1.0]\nmax_m = [2.4, 4.5, 1.0]\nbias_mean_m = 0.5"
    world = simulate(parse_scenario(paper_text(TWR, radio="ideal = true\n" + wall)))
    for a in ANCHORS:
        d = _distance_m(world, a)
        blocked = a == "A1"  # the wall stands between the tag at (0, 2) and A1 at (5.2, 4.3)
        _, r = twr_ranges(world, a)
        assert abs(np.mean(r - d) - (0.5 if blocked else 0.0)) < MEAN_TOL_M
        rx = [e for e in events(world, a) if isinstance(e, Rx)]
        gap = np.array([e.rxp_dbm - e.fpp_dbm for e in rx])
        rxp = np.array([e.rxp_dbm for e in rx])
        if blocked:
            assert np.all(gap > 10.0) and np.allclose(rxp, _rxp_los(d) - 8.0, atol=0.051)
        else:
            assert np.all(gap < 6.0) and np.allclose(rxp, _rxp_los(d), atol=0.051)


def test_packet_loss_rate_per_reception() -> None:
    text = paper_text(
        'kind = "tdoa-periodic"', radio="ideal = true\nloss_prob = 0.1", duration_s=30.0
    )
    world = simulate(parse_scenario(text))
    n_sync = sum(isinstance(e, Tx) for e in events(world, "S0"))
    assert n_sync == 300
    for a in ANCHORS:
        rx = [e for e in events(world, a) if isinstance(e, Rx)]
        n_s = sum(e.frame is Frame.SYNC for e in rx)
        n_r = sum(e.frame is Frame.RANGE for e in rx)
        # SYNC heard with p = 0.9; a RANGE needs the tag's SYNC and the anchor's RANGE: 0.81.
        # Binomial(300, p) within 4 standard deviations.
        assert abs(n_s - 270) < 4 * np.sqrt(300 * 0.9 * 0.1)
        assert abs(n_r - 243) < 4 * np.sqrt(300 * 0.81 * 0.19)
        hb = [e for e in map(parse_line, world.gateways[a].lines) if isinstance(e, Heartbeat)]
        assert hb[-1].rx_err > 0 and hb[-1].rx_ok + hb[-1].rx_err >= 0.95 * 2 * 290


def test_cfo_is_the_transmitters_rate_relative_to_the_receiver() -> None:
    world = simulate(parse_scenario(paper_text('kind = "tdoa-periodic"', duration_s=5.0)))
    y_s = world.unit("S0").clock.lives[0].offset_ppm * 1e-6
    for a in ANCHORS:
        y_a = world.unit(a).clock.lives[0].offset_ppm * 1e-6
        cfo = [e.cfo_ppm for e in events(world, a) if isinstance(e, Rx) and e.frame is Frame.SYNC]
        expected = ((1 + y_s) / (1 + y_a) - 1) * 1e6
        assert np.allclose(cfo, expected, atol=0.0005 + 1e-9)  # three decimals on the wire


def test_cfo_noise_has_the_configured_sigma() -> None:
    text = paper_text(
        'kind = "tdoa-periodic"', radio="ideal = true\ncfo_noise_ppm = 0.03", duration_s=30.0
    )
    world = simulate(parse_scenario(text))
    cfo = np.array(
        [e.cfo_ppm for e in events(world, "A2") if isinstance(e, Rx) and e.frame is Frame.SYNC]
    )
    # 300 samples: the sample std is within +-25 % of 0.03 ppm (4 standard errors of ~4 %);
    # the 0.0005 ppm rounding adds 0.0003 ppm in quadrature, negligible.
    assert abs(cfo.std() / 0.03 - 1) < 0.25


def test_temperature_ramp_is_reported_and_drifts_the_crystal() -> None:
    radio = "ideal = true\n[radio.temperature]\nstart_c = 20.0\nramp_c_per_min = 6.0"
    world = simulate(parse_scenario(paper_text('kind = "twr"', radio=radio, duration_s=60.0)))
    hb = [e for e in map(parse_line, world.gateways["A1"].lines) if isinstance(e, Heartbeat)]
    up_s = np.array([h.uptime_ms for h in hb]) / 1000.0
    assert np.allclose([h.temp_c for h in hb], 20.0 + 0.1 * up_s, atol=0.051)
    clock = world.unit("A1").clock
    r = clock.rate(np.array([0.0, 50.0]), np.array([0, 0]))
    assert (r[1] - r[0]) * 1e6 == pytest.approx(0.2 * 5.0, rel=1e-3)  # 0.2 ppm/degC x 5 degC


def test_segment_obstacle_crossings() -> None:
    p0 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 3.5, 0.0], [1.5, 1.5, 0.0]])
    p1 = np.array([[4.0, 4.0, 0.0], [4.0, 0.0, 0.0], [4.0, 3.5, 0.0], [1.6, 1.6, 0.0]])
    lo, hi = np.array([1.0, 1.0, -1.0]), np.array([2.0, 2.0, 1.0])
    assert crosses_box(p0, p1, lo, hi).tolist() == [True, False, False, True]
    tri = np.array([[1.0, 1.0], [3.0, 1.0], [1.0, 3.0]])
    assert crosses_prism(p0, p1, tri, -1.0, 1.0).tolist() == [True, False, False, True]
    up = np.array([0.0, 0.0, 5.0])
    high = p0 + up, p1 + up
    assert not crosses_prism(*high, tri, -1.0, 1.0).any()


def _two_tag_twr(slot_ms: float):
    tags = ('[[tag]]\nid = "T1"\nposition_m = [0.0, 2.0]\n'
            '[[tag]]\nid = "T2"\nposition_m = [1.0, 2.0]\n')
    proto = f'kind = "twr"\nrate_hz = 10\nslot_ms = {slot_ms}'
    return simulate(parse_scenario(paper_text(proto, tags=tags, duration_s=5.0)))


def test_overlapping_frames_collide_and_cancel_what_they_would_trigger() -> None:
    # Both tags boot at t = 0 and poll at the same local times: their clocks differ by
    # < 20 ppm, so their POLLs stay within the 180 us frame for the first ~9 s.
    world = _two_tag_twr(slot_ms=0.0)
    poll, resp, final = world.outcome.sent
    assert poll.all() and not resp.any() and not final.any()
    assert world.outcome.collided[0].all()
    for a in ANCHORS:
        assert not [e for e in events(world, a) if isinstance(e, (Rx, Tx))]
        hb = [e for e in map(parse_line, world.gateways[a].lines) if isinstance(e, Heartbeat)]
        assert hb[-1].rx_ok == 0 and hb[-1].rx_err > 0


def test_slotted_tags_do_not_collide() -> None:
    world = _two_tag_twr(slot_ms=2.0)
    assert not any(c.any() for c in world.outcome.collided)
    assert all(s.all() for s in world.outcome.sent)

"""The gateway lines the world emits: exact PROTOCOL.md format, counters, BOOT/HB, reboots."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from simcheck import ANCHORS, paper_text

from workbench.gateway.codec import format_line, parse_line
from workbench.model.constants import LSEQ_WRAP, SEQ_WRAP, TICK_S
from workbench.model.events import Boot, Frame, Heartbeat, Rejected, Role, Rx, Tx
from workbench.sim.lines import RxGroup, finish, rx_payloads
from workbench.sim.scenario import parse_scenario
from workbench.sim.world import simulate


def _parsed(world, gw):
    return [parse_line(line) for line in world.gateways[gw].lines]


def _fields(world, gw) -> list[list[bytes]]:
    """Return the comma-separated fields of every line (a cheap view for counter checks)."""
    return [line.split(b",") for line in world.gateways[gw].lines]


@pytest.fixture(scope="module")
def busy_world():
    """80 s, four tags at 200 Hz: more than 65536 lines per anchor, seq wraps many times."""
    tags = "".join(
        f'[[tag]]\nid = "T{i}"\nposition_m = [{0.5 + i}, 2.0]\nrate_hz = 200\n' for i in range(4)
    )
    text = paper_text(
        'kind = "tdoa-periodic"\nsync_interval_ms = 20\nrange_delay_ms = 0.5\nslot_ms = 1.0',
        tags=tags,
        duration_s=80.0,
    )
    return simulate(parse_scenario(text))


@pytest.fixture(scope="module")
def twr_world():
    return simulate(
        parse_scenario(paper_text('kind = "twr"\nrate_hz = 20', radio="", duration_s=10.0))
    )


def test_every_line_is_valid_and_equals_the_codec_formatter(twr_world, busy_world) -> None:
    for world in (twr_world, busy_world):
        for gw in world.gateways:
            lines = world.gateways[gw].lines[:: 1 if world is twr_world else 13]
            for line in lines:
                ev = parse_line(line)
                assert not isinstance(ev, Rejected), line
                assert format_line(ev) == line


def test_fast_rx_formatting_equals_format_line_on_edge_values() -> None:
    g = RxGroup(
        Frame.FINAL,
        ["T1", "T22"],
        np.array([0, 255]),
        np.array([0, (1 << 41) + 5]),
        np.array([-0.04, -99.96]),
        np.array([-100.0, -5.55]),
        np.array([-0.0004, 12.3456]),
        (np.array([1, 2]), np.array([2**40 - 1, 3]), np.array([7, 2**40])),
    )
    got = finish(rx_payloads("A9", [65535, 0], g))
    for line, i in zip(got, range(2)):
        ev = Rx(
            "A9",
            [65535, 0][i],
            Frame.FINAL,
            g.src[i],
            int(g.seq[i]),
            int(g.ts[i]) % 2**40,
            float(g.rxp_dbm[i]),
            float(g.fpp_dbm[i]),
            float(g.cfo_ppm[i]),
            poll_tx_ts=int(g.extras[0][i]),
            resp_rx_ts=int(g.extras[1][i]) % 2**40,
            final_tx_ts=int(g.extras[2][i]) % 2**40,
        )
        assert line == format_line(ev)


def test_lseq_increments_per_line_and_wraps(busy_world) -> None:
    for gw in ANCHORS:
        lseq = np.array([int(f[3]) for f in _fields(busy_world, gw)])
        assert len(lseq) > LSEQ_WRAP
        assert lseq[0] == 0
        assert np.all(np.diff(lseq) % LSEQ_WRAP == 1)
        assert np.count_nonzero(np.diff(lseq) < 0) == len(lseq) // LSEQ_WRAP


def test_over_the_air_seq_counts_per_node_and_wraps(busy_world) -> None:
    seq = np.array([int(f[7]) for f in _fields(busy_world, "S0") if f[4] == b"TX"])
    assert np.all(np.diff(seq) % SEQ_WRAP == 1) and seq.max() == SEQ_WRAP - 1
    ranges = [f for f in _fields(busy_world, "A1") if f[4] == b"RX" and f[5] == b"RANGE"]
    for tag in (b"T0", b"T3"):
        s = np.array([int(f[7]) for f in ranges if f[6] == tag])
        assert np.all(np.diff(s) % SEQ_WRAP == 1)  # noise off: no loss, consecutive


def test_twr_lines_are_reported_by_the_anchor_with_shared_exchange_seq(twr_world) -> None:
    evs = [ev for ev in _parsed(twr_world, "A2") if isinstance(ev, (Rx, Tx))]
    kinds = [(type(ev).__name__, ev.frame.value) for ev in evs]
    assert set(kinds) == {("Rx", "POLL"), ("Tx", "RESP"), ("Rx", "FINAL")}
    for a, b in itertools.pairwise(evs):
        if isinstance(a, Rx) and a.frame is Frame.POLL and isinstance(b, Tx):
            assert b.dst == a.src and b.seq == a.seq
            # delayed TX: planned = rx + 500 us, low 9 bits dropped, plus the TX antenna delay
            reply = round(500e-6 / TICK_S) + 16436
            assert reply - 511 <= (b.ts - a.ts) % 2**40 <= reply
    finals = [ev for ev in evs if isinstance(ev, Rx) and ev.frame is Frame.FINAL]
    assert finals and all(None not in (f.poll_tx_ts, f.resp_rx_ts, f.final_tx_ts) for f in finals)
    assert not [ev for ev in _parsed(twr_world, "S0") if isinstance(ev, (Rx, Tx))]  # idle in TWR


def test_boot_first_and_heartbeats_about_once_a_second(twr_world) -> None:
    evs = _parsed(twr_world, "A1")
    assert isinstance(evs[0], Boot) and evs[0].role is Role.ANCHOR and evs[0].lseq == 0
    assert evs[0].ant_delay_ticks == 16436
    hbs = [ev for ev in evs if isinstance(ev, Heartbeat)]
    assert len(hbs) in (9, 10)
    up = np.array([h.uptime_ms for h in hbs])
    assert np.all(np.abs(np.diff(up) - 1000) <= 1)
    n_rx = np.cumsum([isinstance(ev, Rx) for ev in evs])
    at_hb = [n_rx[i] for i, ev in enumerate(evs) if isinstance(ev, Heartbeat)]
    # rx_ok counts receptions up to the HB; a reception less than report_delay before it
    # may be counted while its line follows the HB.
    assert all(0 <= h.rx_ok - k <= 1 for h, k in zip(hbs, at_hb))
    assert all(h.temp_c == 25.0 for h in hbs)


def test_reboot_restarts_lseq_counter_and_crystal() -> None:
    text = paper_text(
        'kind = "tdoa-periodic"',
        duration_s=12.0,
        extra='[[reboot]]\nnode = "A1"\nat_s = 5.0\ndown_s = 2.0\n',
    )
    world = simulate(parse_scenario(text))
    evs = _parsed(world, "A1")
    boots = [i for i, ev in enumerate(evs) if isinstance(ev, Boot)]
    assert len(boots) == 2 and evs[boots[1]].lseq == 0 and evs[boots[1] - 1].lseq == boots[1] - 1
    t_ns = world.gateways["A1"].t_ns
    gap_s = (t_ns[boots[1]] - t_ns[boots[1] - 1]) * 1e-9
    assert 2.0 <= gap_s < 2.2  # down for 2 s, the last line before it within one SYNC interval
    hb_after = next(ev for ev in evs[boots[1] :] if isinstance(ev, Heartbeat))
    assert hb_after.uptime_ms < 1000
    lives = world.unit("A1").clock.lives
    assert len(lives) == 2 and lives[0].offset_ppm != lives[1].offset_ppm
    assert lives[0].start_ticks != lives[1].start_ticks
    assert len(world.unit("A2").clock.lives) == 1


def test_host_times_are_monotone_and_include_latency(twr_world) -> None:
    sc = twr_world.scenario
    for g in twr_world.gateways.values():
        assert np.all(np.diff(g.t_ns) >= 0)
        assert g.t_ns[0] - sc.host.start_ns >= sc.host.latency_ms * 1e6
    truth_t = twr_world.truth.t_ns
    assert np.all(np.diff(truth_t) >= 0)
    grid = truth_t[(truth_t - sc.host.start_ns) % 100_000_000 == 0]
    assert len(grid) == 101  # 10 Hz over 10 s, both ends

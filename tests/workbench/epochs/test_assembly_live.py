"""A live stream hands each frame out once every gateway has delivered it: the frames and
SYNC rows of the whole-log assembly, tens of milliseconds after the frame instead of the
fixed waits' second; a gateway's watermark and its anchors come from the rows."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tests.support.paths import SAMPLES
from workbench.epochs.assembly import EpochStream, assemble_epochs, stream_windows, time_bases
from workbench.epochs.delivery import Deliveries
from workbench.epochs.params import EpochParams
from workbench.logformat.reader import read_log
from workbench.sim.scenario import parse_scenario
from workbench.sim.session import deliver_world, write_log
from workbench.sim.world import simulate

WINDOW_NS = 20_000_000  # about two serial reads


@pytest.fixture(scope="module")
def head() -> tuple[object, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Return (survey, rx, tx, boot) of the first 8 s of a bundled recording."""
    log = read_log(SAMPLES / "paper-tdoa-100ms.mcap")
    stop = int(log.rx["t_ns"].iloc[0]) + 8_000_000_000
    cut = [t[t["t_ns"] < stop].reset_index(drop=True) for t in (log.rx, log.tx, log.boot)]
    return log.survey, *cut


def _live(survey, rx, tx, boot, complete: bool):  # type: ignore[no-untyped-def]
    params = EpochParams()
    stream = EpochStream(survey, params, lag_ns=int(2 * params.frame_gap_ms * 1e6),
                         complete=complete)
    parts, delay = [], []
    for w_rx, w_tx, w_boot, end in stream_windows(rx, tx, boot, WINDOW_NS):
        got = stream.push(w_rx, w_tx, w_boot, end)
        parts += got
        delay += [end - p.epochs.frames.t_ns for p in got]
    parts += stream.close()
    return time_bases(parts), np.concatenate(delay), stream


def _same_as_whole_log(survey, rx, tx, boot):  # type: ignore[no-untyped-def]
    want, counts = assemble_epochs(rx, tx, survey, EpochParams(), boot=boot)
    got, delay_ns, stream = _live(survey, rx, tx, boot, complete=True)
    assert len(got) == len(want)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a.column_anchor, b.column_anchor)
        for x, y in ((a.frames.t_ns, b.frames.t_ns), (a.frames.tag, b.frames.tag),
                     (a.frames.seq, b.frames.seq), (a.frames.rx_ticks, b.frames.rx_ticks),
                     (a.syncs.t_tx_ticks, b.syncs.t_tx_ticks),
                     (a.syncs.rx_ticks, b.syncs.rx_ticks), (a.syncs.t_ns, b.syncs.t_ns)):
            np.testing.assert_array_equal(x, y)
    assert stream.counts["frames"] == counts["frames"] and stream.counts["range_reports_late"] == 0
    return got, delay_ns


def test_complete_frames_are_the_whole_log_frames_and_come_at_once(head) -> None:  # type: ignore[no-untyped-def]
    survey, rx, tx, boot = head
    got, delay_ns = _same_as_whole_log(survey, rx, tx, boot)
    assert len(got) == 1
    # the host reads every 10 ms: a frame is out within the window after the next read
    # (the first frames wait for the first SYNC), where the fixed waits take a second
    assert np.median(delay_ns) < 3 * WINDOW_NS
    _, fixed_ns, _ = _live(survey, rx, tx, boot, complete=False)
    assert np.median(fixed_ns) >= 2 * EpochParams().frame_gap_ms * 1e6


def test_complete_frames_across_reboots_and_lost_lines(tmp_path) -> None:  # type: ignore[no-untyped-def]
    text = (SAMPLES / "paper-tdoa-100ms.toml").read_text(encoding="utf-8")
    text = text.replace("duration_s = 120.0", "duration_s = 14.0") + """
[[reboot]]
node = "A2"
at_s = 4.0
down_s = 0.5

[[reboot]]
node = "S0"
at_s = 9.0
down_s = 0.3

[link]
lose_line_prob = 0.02
"""
    world = simulate(parse_scenario(text))
    write_log(tmp_path / "f.mcap", world, deliver_world(world))
    log = read_log(tmp_path / "f.mcap")
    got, _ = _same_as_whole_log(log.survey, log.rx, log.tx, log.boot)
    assert len(got) == 2 and len(got[0].column_anchor) > 3  # S0's restart, A2's new column


def test_a_gateway_is_complete_when_its_anchors_heard_it_or_it_delivered_later() -> None:
    d = Deliveries(("A1", "A2", "A3"))
    rx = pd.DataFrame({"t_ns": [10, 12, 30], "gateway": ["g1", "g2", "g2"],
                       "node": ["A1", "A2", "A3"]})
    tx = pd.DataFrame({"t_ns": [11], "gateway": ["g0"], "node": ["S0"], "frame": ["SYNC"]})
    d.note(rx, tx, None, "S0")
    assert d.names == ["g1", "g2", "g0"] and d.sends_tx.tolist() == [False, False, True]
    heard = np.array([[True, True, True], [True, False, False], [False, True, True]])
    last = np.array([20, 5, 5])
    # item 0: every anchor heard it; item 1: g1's A1 heard it, g2 delivered a row at 30;
    # item 2: nobody on g1 heard it and g1's latest row (10) is not later than it (20)
    np.testing.assert_array_equal(d.complete(heard, last), [True, True, True])
    np.testing.assert_array_equal(d.complete(heard, np.array([20, 20, 20])),
                                  [True, True, False])
    # a SYNC epoch also waits for the sync node's TX SYNC, or a later row of its gateway
    np.testing.assert_array_equal(
        d.complete(heard, np.array([5, 5, 5]), np.array([False, True, True])),
        [True, True, True])
    np.testing.assert_array_equal(
        d.complete(heard, np.array([20, 20, 20]), np.array([False, True, True])),
        [False, True, False])
    assert not Deliveries(("A1",)).complete(np.ones((1, 1), bool), np.array([0])).any()


def test_an_awaited_gateway_that_has_not_delivered_yet_keeps_items_open() -> None:
    # a recorder opens its ports one by one: until the last port's first read, a frame is
    # not complete (its buffered lines may hold a report of it), then it is
    rx = pd.DataFrame({"t_ns": [10], "gateway": ["g1"], "node": ["A1"]})
    tx = pd.DataFrame({"t_ns": pd.Series([], dtype=np.int64), "gateway": pd.Series([], dtype=str),
                       "node": pd.Series([], dtype=str), "frame": pd.Series([], dtype=str)})
    heard, last = np.array([[True, False]]), np.array([5])
    unawaited = Deliveries(("A1", "A2"))
    unawaited.note(rx, tx, None, None)
    assert unawaited.complete(heard, last)[0]  # g2's buffered lines would come too late
    d = Deliveries(("A1", "A2"))
    d.expect(["g1", "g2"])
    d.note(rx, tx, None, None)
    assert not d.complete(heard, last)[0]
    d.note(pd.DataFrame({"t_ns": [20], "gateway": ["g2"], "node": ["A2"]}), tx, None, None)
    assert d.complete(heard, last)[0]


def test_a_report_of_a_frame_already_handed_out_is_counted_late(head) -> None:  # type: ignore[no-untyped-def]
    survey, rx, tx, boot = head
    ranges = np.flatnonzero((rx["frame"] == "RANGE").to_numpy())
    again = rx.iloc[[ranges[len(ranges) // 2]]].copy()  # a gateway repeats one report
    again["t_ns"] += 100_000_000  # 0.1 s on: its frame is out (within a frame gap, 0.5 s)
    late_rx = pd.concat([rx, again]).sort_values("t_ns", kind="stable").reset_index(drop=True)
    _, _, stream = _live(survey, late_rx, tx, boot, complete=True)
    _, _, clean = _live(survey, rx, tx, boot, complete=True)
    assert stream.counts["range_reports_late"] == 1
    assert stream.counts["frames"] == clean.counts["frames"]

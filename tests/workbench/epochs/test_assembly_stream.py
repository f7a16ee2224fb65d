"""Epoch assembly fed in host-time windows hands out the one-window result: the same frames
and SYNC rows whatever the window, across restarts, lost lines and missing sync_tx_ts; a
reception later than the lag is counted, not placed."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tests.support.paths import SAMPLES
from tests.support.tdoa_synth import SynthLog, make_log
from workbench.epochs.assembly import (
    EpochStream,
    assemble_epochs,
    stream_windows,
    time_bases,
)
from workbench.epochs.params import EpochParams
from workbench.epochs.tdoa import Epochs
from workbench.logformat.reader import read_log
from workbench.model.errors import MethodError


def _streamed(lg: SynthLog, window_s: float, lag_ns: int | None = None) -> tuple[
        list[Epochs], dict[str, int], list[int]]:
    stream = EpochStream(lg.survey, EpochParams(), lag_ns=lag_ns)
    parts, columns = [], []
    for rx, tx, boot, end in stream_windows(lg.rx, lg.tx, None, int(window_s * 1e9)):
        got = stream.push(rx, tx, boot, end)
        parts += got
        columns += [len(p.epochs.column_anchor) for p in got]
    parts += stream.close()
    return time_bases(parts), stream.counts, columns


def _same(a: Epochs, b: Epochs) -> None:
    for got, want in ((a.frames.t_ns, b.frames.t_ns), (a.frames.tag, b.frames.tag),
                      (a.frames.seq, b.frames.seq), (a.frames.rx_ticks, b.frames.rx_ticks),
                      (a.frames.rxp_dbm, b.frames.rxp_dbm),
                      (a.syncs.t_tx_ticks, b.syncs.t_tx_ticks),
                      (a.syncs.rx_ticks, b.syncs.rx_ticks), (a.syncs.t_ns, b.syncs.t_ns),
                      (a.column_anchor, b.column_anchor)):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("window_s", [0.03, 0.4, 3.0])
@pytest.mark.parametrize("extra", [True, False])
def test_windows_hand_out_the_one_window_epochs(window_s: float, extra: bool) -> None:
    # an anchor restart (a clock column appears mid-stream), 10 % lost lines, SYNCs matched
    # by seq when the anchors do not report sync_tx_ts
    lg = make_log(21, duration_s=15.0, loss_prob=0.1, reboots={"B": 7.03},
                  with_sync_extra=extra)
    whole, counts = assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams())
    parts, stream_counts, columns = _streamed(lg, window_s)
    assert stream_counts == counts and counts["clock_columns"] == 4
    assert columns[0] == 3 and columns[-1] == 4  # B's second power-up appended as it came
    assert len(parts) == len(whole) == 1
    _same(parts[0], whole[0])


def test_a_sync_node_restart_starts_a_second_time_base_in_the_stream() -> None:
    lg = make_log(22, duration_s=12.0, reboots={"S": 6.05})
    whole, counts = assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams())
    parts, stream_counts, _ = _streamed(lg, 0.5)
    assert counts["sync_clock_segments"] == 2 and stream_counts == counts
    for a, b in zip(parts, whole, strict=True):
        _same(a, b)


def test_a_reception_later_than_the_lag_is_counted_and_left_out() -> None:
    lg = make_log(23, duration_s=6.0)
    rx = lg.rx.copy()
    late = np.flatnonzero((rx["frame"] == "SYNC").to_numpy())[30]
    # frame gaps of 50 ms, the shortest lag (100 ms): a SYNC epoch is handed out 50 ms after
    # its first source, and this reception's gateway delivers it 200 ms late (less than the
    # 250 ms that would read as a restart of the sync node's clock)
    params = EpochParams(frame_gap_ms=50.0)
    rx.loc[late, "t_ns"] += 200_000_000
    rx = rx.sort_values("t_ns", kind="stable").reset_index(drop=True)
    lg2 = SynthLog(**{**lg.__dict__, "rx": rx})
    stream = EpochStream(lg.survey, params, lag_ns=100_000_000)
    parts = []
    for w_rx, w_tx, boot, end in stream_windows(lg2.rx, lg2.tx, None, 20_000_000):
        parts += stream.push(w_rx, w_tx, boot, end)
    parts += stream.close()
    assert stream.counts["sync_receptions_late"] == 1
    _, whole = assemble_epochs(lg2.rx, lg2.tx, lg2.survey, params)
    assert whole["sync_receptions_late"] == 0  # one window: nothing is ever late


def test_windows_must_come_in_time_order_and_the_lag_cover_two_frame_gaps() -> None:
    lg = make_log(24, duration_s=2.0)
    with pytest.raises(MethodError, match="at least two frame gaps"):
        EpochStream(lg.survey, EpochParams(), lag_ns=600_000_000)
    stream = EpochStream(lg.survey, EpochParams())
    empty = lg.rx.iloc[:0]
    stream.push(empty, lg.tx.iloc[:0], None, 2_000)
    with pytest.raises(MethodError, match="time order"):
        stream.push(empty, lg.tx.iloc[:0], None, 1_000)


def test_tables_out_of_time_order_are_sorted_for_the_one_window_stream() -> None:
    lg = make_log(25, duration_s=5.0)
    shuffled = lg.rx.iloc[np.random.default_rng(0).permutation(len(lg.rx))]
    a, _ = assemble_epochs(pd.DataFrame(shuffled), lg.tx, lg.survey, EpochParams())
    b, _ = assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams())
    _same(a[0], b[0])


def test_the_sync_nodes_power_up_read_after_the_anchors_is_not_a_restart() -> None:
    # A recorder opens its ports one after another: the lines the sync node's gateway had
    # buffered (its BOOT, its first TX SYNCs) are stamped when its port is read, after
    # anchors' receptions of those SYNCs. That is its power-up, not a second time base; a
    # BOOT after its first TX SYNC still restarts its clock.
    lg = read_log(SAMPLES / "paper-tdoa-100ms.mcap", tables={"rx", "tx", "boot"})
    survey = lg.survey
    assert survey is not None
    sync = survey.sync_nodes[0]
    tx, boot = lg.tx.copy(), lg.boot.copy()
    opened = int(lg.rx["t_ns"].iloc[0]) + 250_000_000  # 2-3 SYNCs buffered
    for table in (tx, boot):
        own = (table["node"] == sync).to_numpy()
        table.loc[own, "t_ns"] = np.maximum(table.loc[own, "t_ns"].to_numpy(), opened)
    _, counts = assemble_epochs(lg.rx, tx, survey, EpochParams(), boot=boot)
    assert counts["sync_clock_segments"] == 1
    reboot = boot[boot["node"] == sync].assign(t_ns=int(tx["t_ns"].iloc[len(tx) // 2]))
    _, counts = assemble_epochs(lg.rx, tx, survey, EpochParams(),
                                boot=pd.concat([boot, reboot], ignore_index=True))
    assert counts["sync_clock_segments"] == 2


def _stalled(rx: pd.DataFrame, tx: pd.DataFrame, gateway: str, at_ns: int, stall_ns: int
             ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Return the tables as a recorder whose read of ``gateway`` stalled for ``stall_ns``
    from ``at_ns`` would log them: the lines it buffered meanwhile stamped when read."""
    out = []
    for table in (rx, tx):
        t = table["t_ns"].to_numpy()
        held = (table["gateway"] == gateway).to_numpy() & (t >= at_ns) & (t < at_ns + stall_ns)
        table = table.assign(t_ns=np.where(held, at_ns + stall_ns, t))
        out.append(table.sort_values("t_ns", kind="stable", ignore_index=True))
    return out[0], out[1]


@pytest.mark.parametrize(("gateway", "stall_s"), [("A1", 0.4), ("A2", 3.0), ("S0", 1.0)])
def test_a_stalled_read_is_neither_an_anchor_restart_nor_a_sync_node_restart(
        gateway: str, stall_s: float) -> None:
    # the stalled gateway's lines come late and in a burst: its anchor's device steps are
    # shorter than the host steps, and its SYNC lines (or receptions) come after later SYNCs
    lg = read_log(SAMPLES / "paper-tdoa-100ms.mcap", tables={"rx", "tx", "boot"})
    assert lg.survey is not None
    _, want = assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams(), boot=lg.boot)
    at = int(lg.rx["t_ns"].iloc[0]) + 30_000_000_000
    rx, tx = _stalled(lg.rx, lg.tx, gateway, at, int(stall_s * 1e9))
    whole, got = assemble_epochs(rx, tx, lg.survey, EpochParams(), boot=lg.boot)
    assert got["clock_columns"] == want["clock_columns"] == 3
    assert got["sync_clock_segments"] == want["sync_clock_segments"] == 1
    stream = EpochStream(lg.survey, EpochParams())
    parts = []
    for w_rx, w_tx, w_boot, end in stream_windows(rx, tx, lg.boot, 700_000_000):
        parts += stream.push(w_rx, w_tx, w_boot, end)
    streamed = time_bases(parts + stream.close())
    assert len(streamed) == len(whole) == 1
    if stall_s * 1e9 < stream.lag_ns:
        _same(streamed[0], whole[0])
    else:  # later than the stream's lag: left out of a stream, and counted
        assert stream.counts["sync_receptions_late"] > 0
        assert stream.counts["clock_columns"] == 3 and stream.counts["sync_clock_segments"] == 1

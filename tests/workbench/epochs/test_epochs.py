"""Epoch assembly on a seeded log: frames, SYNC matching, seq wrap, restarts, bad inputs."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pandas as pd
import pytest

from tests.support.tdoa_synth import SYNC_M, SynthLog, make_log
from workbench.epochs.assembly import assemble_epochs
from workbench.epochs.params import EpochParams
from workbench.epochs.tdoa import Epochs
from workbench.model.constants import C_AIR_M_S, TICK_S
from workbench.model.errors import MethodError


def _one(lg: SynthLog, **kw: Any) -> tuple[Epochs, dict[str, int]]:
    parts, counts = assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams(**kw))
    assert len(parts) == 1
    return parts[0], counts


def test_every_range_frame_becomes_one_epoch_across_seq_wraps() -> None:
    # 40 s at 10 Hz: 400 RANGE frames, the 8-bit seq wraps once; host times keep them apart
    lg = make_log(1, duration_s=40.0)
    ep, counts = _one(lg)
    assert counts["frames"] == len(ep.frames) == 400
    assert (np.diff(ep.frames.t_ns) > 0).all()
    assert ep.frames.seq.tolist() == [i % 256 for i in range(400)]
    assert np.isfinite(ep.frames.rx_ticks).all()


def test_sync_table_holds_each_sync_once_with_its_zeta() -> None:
    lg = make_log(2, duration_s=10.0)
    ep, counts = _one(lg)
    assert counts["syncs"] == len(ep.syncs.t_tx_ticks) == 100
    dt_s = np.diff(ep.syncs.t_tx_ticks) * TICK_S
    skew = lg.skews_ppm["S"] * 1e-6
    np.testing.assert_allclose(dt_s, 0.1 * (1 + skew), atol=1e-10)  # sync clock ticks, no TX noise
    d = np.linalg.norm(ep.anchors_m - np.asarray(SYNC_M), axis=1)
    np.testing.assert_allclose(ep.syncs.zeta_ticks * TICK_S, d / C_AIR_M_S)


def test_local_times_span_the_40_bit_wrap_as_one_line() -> None:
    lg = make_log(3, duration_s=40.0)  # 40 s = 2.3 wraps of every counter
    ep, _ = _one(lg, power_bias_correction=False)
    for k, anchor in enumerate(ep.anchors):
        rx = ep.syncs.rx_ticks[:, k]
        slope = np.diff(rx) / np.diff(ep.syncs.t_tx_ticks)
        rel = (1 + lg.skews_ppm[anchor] * 1e-6) / (1 + lg.skews_ppm["S"] * 1e-6)
        # 150 ps stamps on both ends of a 100 ms interval: 2 * 9.6 ticks / 6.4e9 ticks = 3e-9
        np.testing.assert_allclose(slope, rel, atol=2e-8)


def test_syncs_match_by_seq_when_the_extra_is_missing() -> None:
    with_extra, _ = _one(make_log(4, duration_s=8.0))
    without, counts = _one(make_log(4, duration_s=8.0, with_sync_extra=False))
    assert counts["sync_receptions_unmatched"] == 0
    np.testing.assert_array_equal(with_extra.syncs.rx_ticks, without.syncs.rx_ticks)


def test_syncs_come_from_the_extra_alone_without_tx_lines() -> None:
    a, _ = _one(make_log(5, duration_s=8.0))
    b, _ = _one(make_log(5, duration_s=8.0, with_tx_lines=False))
    np.testing.assert_array_equal(a.syncs.t_tx_ticks, b.syncs.t_tx_ticks)


def test_an_anchor_reboot_starts_a_new_clock_column() -> None:
    lg = make_log(6, duration_s=20.0, reboots={"B": 10.02})
    ep, counts = _one(lg)
    assert counts["clock_columns"] == 4
    # each anchor's first power-up is its own column; a later one is appended
    assert [ep.anchors[i] for i in ep.column_anchor] == ["A", "B", "C", "B"]
    b_old, b_new = ep.syncs.rx_ticks[:, 1], ep.syncs.rx_ticks[:, 3]
    assert np.isfinite(b_old[:100]).all() and np.isnan(b_old[100:]).all()
    assert np.isnan(b_new[:100]).all() and np.isfinite(b_new[100:]).all()


def test_duplicate_reports_are_dropped_and_counted() -> None:
    lg = make_log(7, duration_s=5.0)
    rng = np.random.default_rng(0)
    rng_rows = lg.rx[lg.rx["frame"] == "RANGE"].sample(10, random_state=1)
    rx = pd.concat([lg.rx, rng_rows], ignore_index=True)
    rx = rx.iloc[rng.permutation(len(rx))].sort_values("t_ns", kind="stable")
    parts, counts = assemble_epochs(rx, lg.tx, lg.survey, EpochParams())
    assert counts["range_reports_duplicate"] == 10
    assert len(parts[0].frames) == 50


def _same_epochs(a: Epochs, b: Epochs) -> None:
    for got, want in (
        (a.frames.t_ns, b.frames.t_ns),
        (a.frames.tag, b.frames.tag),
        (a.frames.seq, b.frames.seq),
        (a.frames.rx_ticks, b.frames.rx_ticks),
        (a.frames.rxp_dbm, b.frames.rxp_dbm),
        (a.syncs.t_tx_ticks, b.syncs.t_tx_ticks),
        (a.syncs.rx_ticks, b.syncs.rx_ticks),
        (a.column_anchor, b.column_anchor),
    ):
        np.testing.assert_array_equal(got, want)


def test_epochs_do_not_depend_on_the_row_order_of_the_log() -> None:
    # a merged capture need not be time-ordered: frames, SYNCs and clock columns are the same
    lg = make_log(13, duration_s=12.0, loss_prob=0.1, reboots={"C": 6.02})
    rx = lg.rx.iloc[np.random.default_rng(2).permutation(len(lg.rx))].reset_index(drop=True)
    tx = lg.tx.iloc[::-1].reset_index(drop=True)
    ordered, counts = _one(lg)
    shuffled, counts_shuffled = _one(replace(lg, rx=rx, tx=tx))
    assert counts == counts_shuffled and counts["clock_columns"] == 4
    _same_epochs(shuffled, ordered)


def test_a_duplicate_report_keeps_the_earliest_copy_in_any_row_order() -> None:
    # each copy arrives 1 ms after the original with another timestamp: dropped, not used
    lg = make_log(14, duration_s=5.0)
    dup = lg.rx[lg.rx["frame"] == "RANGE"].sample(12, random_state=3).copy()
    dup["t_ns"] += 1_000_000
    dup["ts"] += 5000
    rx = pd.concat([lg.rx, dup], ignore_index=True)
    rx = rx.iloc[np.random.default_rng(4).permutation(len(rx))].reset_index(drop=True)
    clean, _ = _one(lg)
    parts, counts = assemble_epochs(rx, lg.tx, lg.survey, EpochParams())
    assert counts["range_reports_duplicate"] == 12
    _same_epochs(parts[0], clean)


def test_a_log_without_range_receptions_is_refused() -> None:
    lg = make_log(8, duration_s=2.0)
    rx = lg.rx[lg.rx["frame"] != "RANGE"]
    with pytest.raises(MethodError, match="no RX RANGE events"):
        assemble_epochs(rx, lg.tx, lg.survey, EpochParams())


def test_a_log_without_syncs_is_refused() -> None:
    lg = make_log(9, duration_s=2.0)
    rx = lg.rx[lg.rx["frame"] != "SYNC"]
    with pytest.raises(MethodError, match="no RX SYNC events"):
        assemble_epochs(rx, lg.tx, lg.survey, EpochParams())


def test_too_few_surveyed_anchors_is_refused() -> None:
    lg = make_log(10, duration_s=2.0)
    rx = lg.rx[lg.rx["node"] != "C"]
    with pytest.raises(MethodError, match="only 2 surveyed anchor"):
        assemble_epochs(rx, lg.tx, lg.survey, EpochParams())


def test_an_unknown_tag_or_sync_node_is_refused() -> None:
    lg = make_log(11, duration_s=2.0)
    with pytest.raises(MethodError, match="tag 'T9' sent no RANGE"):
        assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams(), tag="T9")
    with pytest.raises(MethodError, match="'A' is not a sync node"):
        assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams(sync_node="A"))


def test_syncs_without_extra_or_tx_lines_are_refused() -> None:
    lg = make_log(12, duration_s=2.0, with_sync_extra=False, with_tx_lines=False)
    with pytest.raises(MethodError, match="no SYNC of S can be placed in its time base"):
        assemble_epochs(lg.rx, lg.tx, lg.survey, EpochParams())

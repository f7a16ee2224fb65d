"""Causal clock models fed the SYNC table in chunks map every reception exactly as the
whole-table model does, and their traces are the whole table's."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from clock_synth import SynthClocks, make_clocks

from workbench.clocks.base import ClockParams, ClockStatus, NoiseSource
from workbench.clocks.history import KEEP_TRACE, ClockStream, sync_rows
from workbench.clocks.registry import ClockModel, estimate_clocks, open_clock
from workbench.model.errors import MethodError

CAUSAL = (ClockModel.TWO_SYNC, ClockModel.KF, ClockModel.LPS)
PARAMS = ClockParams(noise=NoiseSource.TCXO)


@pytest.mark.parametrize("model", CAUSAL)
@pytest.mark.parametrize("chunk", [1, 7, 64])
def test_chunked_stream_maps_receptions_like_the_whole_table(model: ClockModel,
                                                             chunk: int) -> None:
    s = make_clocks(31, miss_prob=0.2)
    whole = estimate_clocks(model, s.syncs, s.query_ticks, PARAMS)
    stream = open_clock(model, PARAMS, s.syncs.anchors, s.syncs.zeta_ticks)
    n = len(s.syncs.t_tx_ticks)
    t, v = np.empty_like(whole.t_sync_ticks), np.empty_like(whole.var_ticks2)
    parts = []
    for lo in range(0, n, chunk):
        stream.advance(sync_rows(s.syncs, lo, lo + chunk))
        # the queries of this chunk's SYNC intervals: one row per SYNC, after it
        rows = np.arange(lo, min(lo + chunk, n))
        ti, vi, si = stream.estimate(s.query_ticks[rows])
        t[rows], v[rows] = ti, vi
        parts.append(si)
    st = np.concatenate(parts)
    np.testing.assert_array_equal(t, whole.t_sync_ticks)
    np.testing.assert_array_equal(v, whole.var_ticks2)
    np.testing.assert_array_equal(st, whole.status)
    assert stream.trace().equals(whole.trace)


def test_a_kalman_stream_needs_its_noise_given_with_auto() -> None:
    s = make_clocks(32)
    with pytest.raises(MethodError, match='noise = "auto"'):
        open_clock(ClockModel.KF, ClockParams(), s.syncs.anchors, s.syncs.zeta_ticks)


def _chunked(stream, s, chunk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t, var, status) of each chunk's queries, mapped after the chunk's SYNCs."""
    n, out = len(s.syncs.t_tx_ticks), []
    for lo in range(0, n, chunk):
        stream.advance(sync_rows(s.syncs, lo, lo + chunk))
        out.append(stream.estimate(s.query_ticks[lo : min(lo + chunk, n)]))
    return tuple(np.concatenate(parts) for parts in zip(*out, strict=True))


def _traceless(model: ClockModel, s: SynthClocks, params: ClockParams = PARAMS) -> ClockStream:
    """Return ``model``'s stream opened as a replay without clock trace opens it."""
    token = KEEP_TRACE.set(False)
    try:
        return open_clock(model, params, s.syncs.anchors, s.syncs.zeta_ticks)
    finally:
        KEEP_TRACE.reset(token)


@pytest.mark.parametrize("model", [*CAUSAL, ClockModel.RTS])
def test_a_stream_without_trace_lets_old_syncs_go_and_maps_the_same(model: ClockModel) -> None:
    # 200 s of SYNCs, beyond the 60 s a stream without trace keeps behind its receptions
    s = make_clocks(33, n_sync=2000, miss_prob=0.2)
    kept = open_clock(model, PARAMS, s.syncs.anchors, s.syncs.zeta_ticks)
    pruned = _traceless(model, s)
    want, got = _chunked(kept, s, 50), _chunked(pruned, s, 50)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(a, b)
    if model in CAUSAL:
        whole = estimate_clocks(model, s.syncs, s.query_ticks, PARAMS)
        np.testing.assert_array_equal(got[0], whole.t_sync_ticks)
        np.testing.assert_array_equal(got[1], whole.var_ticks2)
        np.testing.assert_array_equal(got[2], whole.status)
    assert pruned.dropped > 1000 and len(pruned.buffer) < 800
    with pytest.raises(MethodError, match="no clock trace"):
        pruned.trace()
    with pytest.raises(MethodError, match="time order"):  # a reception of the first second
        pruned.estimate(s.query_ticks[:1])


@pytest.mark.parametrize("min_syncs", [2, 5])
@pytest.mark.parametrize("model", [ClockModel.TWO_SYNC, ClockModel.LPS])
def test_a_column_that_stops_hearing_syncs_keeps_its_last_two(model: ClockModel,
                                                               min_syncs: int) -> None:
    # column 1 hears no SYNC after 30 s and column 2 none at all, and both keep receiving:
    # 170 s later column 1's receptions are still stale (its last two SYNCs kept, and the
    # count of the others: more than min_syncs), column 2's not ready, as in the whole table
    params = replace(PARAMS, min_syncs=min_syncs)
    s = make_clocks(34, n_sync=2000, miss_prob=0.2)
    rx = s.syncs.rx_ticks.copy()
    rx[300:, 1] = np.nan
    rx[:, 2] = np.nan
    s = replace(s, syncs=replace(s.syncs, rx_ticks=rx))
    whole = estimate_clocks(model, s.syncs, s.query_ticks, params)
    pruned = _traceless(model, s, params)
    got = _chunked(pruned, s, 50)
    for a, b in zip((whole.t_sync_ticks, whole.var_ticks2, whole.status), got, strict=True):
        np.testing.assert_array_equal(a, b)
    assert (got[2][400:, 1] == ClockStatus.STALE).all()
    assert (got[2][:, 2] == ClockStatus.NOT_READY).all()
    assert pruned.dropped > 1000 and pruned.buffer.unheld[1] > 200


@pytest.mark.parametrize("model", [ClockModel.TWO_SYNC, ClockModel.LPS])
def test_the_state_kept_does_not_grow_with_the_syncs(model: ClockModel) -> None:
    # 150 s and 600 s of SYNCs: past the 60 s horizon the stream holds the same rows, and
    # bytes for at most twice them (the arrays double as they grow)
    held = []
    for n_sync in (1500, 6000):
        s = make_clocks(35, n_sync=n_sync, miss_prob=0.2)
        stream = _traceless(model, s)
        _chunked(stream, s, 50)
        held.append((len(stream.buffer), stream.nbytes))
    (rows_n, bytes_n), (rows_4n, bytes_4n) = held
    k_count = len(s.syncs.anchors)
    assert rows_n < 700  # 60 s of SYNCs at 10 Hz, 16 rows and a chunk of 50
    assert abs(rows_4n - rows_n) <= 2 * k_count  # the columns' last two SYNCs
    row_bytes = 16 + 8 * k_count + (9 * k_count if model is ClockModel.LPS else 0)
    assert max(bytes_n, bytes_4n) <= 2 * 700 * row_bytes

"""Causal clock models fed the SYNC table in chunks map every reception exactly as the
whole-table model does, and their traces are the whole table's."""

from __future__ import annotations

import numpy as np
import pytest
from clock_synth import make_clocks

from workbench.clocks.base import ClockParams, NoiseSource
from workbench.clocks.history import KEEP_TRACE, sync_rows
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


@pytest.mark.parametrize("model", [ClockModel.KF, ClockModel.RTS])
def test_a_stream_without_trace_lets_old_syncs_go_and_maps_the_same(model: ClockModel) -> None:
    # 200 s of SYNCs, beyond the 60 s a stream without trace keeps behind its receptions
    s = make_clocks(33, n_sync=2000, miss_prob=0.2)
    kept = open_clock(model, PARAMS, s.syncs.anchors, s.syncs.zeta_ticks)
    token = KEEP_TRACE.set(False)
    try:
        pruned = open_clock(model, PARAMS, s.syncs.anchors, s.syncs.zeta_ticks)
    finally:
        KEEP_TRACE.reset(token)
    want, got = _chunked(kept, s, 50), _chunked(pruned, s, 50)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(a, b)
    if model is ClockModel.KF:
        whole = estimate_clocks(model, s.syncs, s.query_ticks, PARAMS)
        np.testing.assert_array_equal(got[0], whole.t_sync_ticks)
        np.testing.assert_array_equal(got[1], whole.var_ticks2)
        np.testing.assert_array_equal(got[2], whole.status)
    assert pruned.dropped > 1000 and len(pruned.buffer) < 800
    with pytest.raises(MethodError, match="no clock trace"):
        pruned.trace()
    with pytest.raises(MethodError, match="time order"):  # a reception of the first second
        pruned.estimate(s.query_ticks[:1])

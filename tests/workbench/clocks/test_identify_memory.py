"""The identification's memory: no more than a few floats per SYNC and column beyond the series,
whatever its length, and the Whittle likelihood summed by blocks of frequencies is the
likelihood summed in one piece (rounding apart), which finds the generator's truth."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from test_identify import TCXO, _syncs

from workbench.clocks import identify, whittle
from workbench.clocks.base import ClockParams
from workbench.clocks.noise import column_params

#: Float64 values per SYNC and column the identification may hold at once beyond the series:
#: the gridded phases and their gated copy, the Whittle stage's differences, taper weights
#: and transform, and one of the Allan stage's second differences.
_FLOATS_PER_SAMPLE = 6


def _peak_bytes(n_sync: int, k: int) -> int:
    """Return the tracemalloc peak of column_params on n_sync SYNCs of k anchors (input aside)."""
    s = _syncs(7, [TCXO] * k, n_sync=n_sync)
    identify._CACHE.clear()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    column_params(s, ClockParams())
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak


def test_peak_memory_grows_by_a_few_floats_per_sync_and_column(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # blocks of 32,000 values (500 frequencies of 8 anchors): both series span several
    monkeypatch.setattr(whittle, "_BLOCK_VALUES", 32000)
    k, n = 8, 1000
    short, long = _peak_bytes(n, k), _peak_bytes(4 * n, k)
    # before the blocks the Whittle stage alone took 16 K^2 bytes per SYNC (its (4, F, K, K)
    # spectra and their products with the weights), 0.5 kB per SYNC and column at K = 8
    assert long - short <= _FLOATS_PER_SAMPLE * 8 * (3 * n) * k, (short, long)


def test_the_blocked_likelihood_is_the_one_piece_likelihood(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = _syncs(8, [TCXO, TCXO, (2e-17, 2e-18)], n_sync=4000)
    identify._CACHE.clear()
    whole = identify.identify_clocks(s)
    monkeypatch.setattr(whittle, "_BLOCK_VALUES", 900)  # 100 frequencies of 3 anchors
    identify._CACHE.clear()
    blocked = identify.identify_clocks(s)
    for a, b in zip(whole.columns, blocked.columns):
        # the same sums in another order: rounding, amplified by the scoring steps' solves
        np.testing.assert_allclose(b.model, a.model, rtol=1e-9, atol=0.0)
        assert (a.h0.upper_bound, a.hm2.upper_bound) == (b.h0.upper_bound, b.hm2.upper_bound)


def test_a_long_series_in_blocks_finds_the_generators_noise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # 40,000 SYNCs (67 minutes at 10 Hz) of a TCXO, a crystal and a TCXO, in 20 blocks
    noise = [TCXO, (2e-17, 2e-18), TCXO]
    monkeypatch.setattr(whittle, "_BLOCK_VALUES", 9000)
    identify._CACHE.clear()
    ident = identify.identify_clocks(_syncs(9, noise, n_sync=40000))
    for n, (h0, hm2) in zip(ident.columns, noise):
        for fig, truth in ((n.h0, h0), (n.hm2, hm2)):
            assert not fig.upper_bound, (n.anchor, fig)
            # within 3 standard errors (the Whittle stage's, from its Fisher information)
            assert abs(fig.value - truth) <= 3.0 * fig.se, (n.anchor, fig, truth)
            assert fig.se < 0.2 * truth  # and resolved: an hour of SYNCs pins both terms
    assert not math.isnan(ident.sync_period_s)

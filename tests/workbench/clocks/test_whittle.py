"""The Whittle stage from a degenerate start: an Allan fit that put whole blocks at zero, one
of several solutions of equal residual, still leads to the same likelihood optimum."""

from __future__ import annotations

import numpy as np
import pytest
from test_identify import TCXO, _syncs

from workbench.clocks import identify
from workbench.clocks.whittle import whittle_fit


def _allan_start() -> tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]:
    """Return (phases (N, 3) s, SYNC period s, Allan theta, its se, terms kept) of 3 TCXOs."""
    s = _syncs(3, [TCXO] * 3, n_sync=600)
    grid, period = identify.sync_grid(s.t_tx_ticks)  # type: ignore[misc]
    x = identify.reject_outliers(identify.gridded_phase_s(s, grid))
    e = identify._entries(*identify.allan_covariances(x, period), period)
    theta, se, keep = identify._fit_selecting_flicker(e, 3, True)
    return x, period, theta, se, keep


@pytest.mark.parametrize("start", ["all zero", "first anchor's block zero", "sync node's zero"])
def test_the_whittle_fit_reaches_the_same_optimum_from_a_degenerate_start(start: str) -> None:
    x, period, theta, _, keep = _allan_start()
    degenerate = theta.copy()
    blocks = {"all zero": slice(None), "first anchor's block zero": slice(0, 4),
              "sync node's zero": slice(12, 16)}
    degenerate[blocks[start]] = 0.0
    ref, se = whittle_fit(x, period, theta, keep, True)
    with np.errstate(over="raise", invalid="raise"):
        got, got_se = whittle_fit(x, period, degenerate, keep, True)
    assert np.all(np.isfinite(got)) and np.all(np.isfinite(got_se[keep]))
    # six scoring steps from either start end well inside one standard error of each other
    assert np.all(np.abs(got - ref)[keep] <= 0.2 * se[keep])

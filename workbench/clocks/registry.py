"""The clock-model registry: :class:`ClockModel` names each model, :data:`CLOCK_MODELS` maps it.

Each model is a function ``(SyncTable, query_ticks (n, K), ClockParams) -> ClockEstimate``.
"""

from __future__ import annotations

import enum
from collections.abc import Callable

import numpy as np

from workbench.clocks.base import (
    ClockEstimate,
    ClockParams,
    SyncTable,
)
from workbench.clocks.kf import kalman
from workbench.clocks.lps import lps
from workbench.clocks.rts import rts
from workbench.clocks.two_sync import two_sync


class ClockModel(enum.StrEnum):
    """The clock models a pipeline can use."""

    TWO_SYNC = "two-sync"
    KF = "kf"
    RTS = "rts"
    LPS = "lps"


ClockFn = Callable[[SyncTable, np.ndarray, ClockParams], ClockEstimate]

#: Clock model -> (function, one line on what it is).
CLOCK_MODELS: dict[ClockModel, tuple[ClockFn, str]] = {
    ClockModel.TWO_SYNC: (
        two_sync,
        "skew from the last two SYNCs (the paper's eq. 2-3, corrected)",
    ),
    ClockModel.KF: (kalman, "causal Kalman filter on [offset, skew] with oscillator process noise"),
    ClockModel.RTS: (rts, "Rauch-Tung-Striebel smoother over the SYNCs on both sides"),
    ClockModel.LPS: (lps, "Bitcraze LPS clock-ratio estimator (accept 0.03 ppm, blend, bucket)"),
}


def estimate_clocks(
    model: ClockModel, syncs: SyncTable, query_ticks: np.ndarray, params: ClockParams
) -> ClockEstimate:
    """Return the receptions ``query_ticks`` (n, K) mapped to sync-node time by ``model``."""
    fn, _ = CLOCK_MODELS[model]
    return fn(syncs, query_ticks, params)

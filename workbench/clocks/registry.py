"""The clock-model registry: :class:`ClockModel` names each model, :data:`CLOCK_MODELS` maps it.

Each model is a function ``(SyncTable, query_ticks (n, K), ClockParams) -> ClockEstimate``.
"""

from __future__ import annotations

import enum
from collections.abc import Callable

import numpy as np
import pandas as pd

from workbench.clocks.base import (
    ClockEstimate,
    ClockParams,
    KfBackend,
    NoiseSource,
    SyncTable,
)
from workbench.clocks.history import ClockStream, SyncBuffer
from workbench.clocks.kf import KfStream, kalman
from workbench.clocks.lps import LpsStream, lps
from workbench.clocks.noise import fixed_params
from workbench.clocks.rts import FixedLagRtsStream, rts
from workbench.clocks.two_sync import TwoSyncStream, two_sync
from workbench.model.errors import MethodError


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


class WholeTableClock:
    """A model without a stream of its own, run over every SYNC so far at each estimate.

    For the smoother (``rts``: not causal, so only a single window of the whole table gives
    its replay result) and the filterpy backend of ``kf`` (its reference implementation).
    """

    def __init__(self, fn: ClockFn, params: ClockParams, anchors: tuple[str, ...],
                 zeta_ticks: np.ndarray) -> None:
        self.fn, self.params = fn, params
        self.buffer = SyncBuffer(anchors, zeta_ticks)
        self._trace: tuple[int, pd.DataFrame] | None = None

    def advance(self, chunk: SyncTable) -> None:
        """Take the next rows of the SYNC table."""
        self.buffer.append(chunk)

    def estimate(self, query_ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (t_sync, var, status) (n, K) of receptions against the SYNCs so far."""
        est = self.fn(self.buffer.table, query_ticks, self.params)
        self._trace = (len(self.buffer), est.trace)
        return est.t_sync_ticks, est.var_ticks2, est.status

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
              cols: tuple[ClockParams, ...] | None = None) -> None:
        """Take the columns appended to the table (every column's ``anchors``, ``zeta``)."""
        self.buffer.widen(anchors, zeta_ticks)
        self._trace = None

    def trace(self) -> pd.DataFrame:
        """Return the clock trace of the SYNCs so far."""
        if self._trace is None or self._trace[0] != len(self.buffer):
            empty = np.empty((0, len(self.buffer.anchors)))
            self._trace = (len(self.buffer), self.fn(self.buffer.table, empty, self.params).trace)
        return self._trace[1]


def open_clock(
    model: ClockModel,
    params: ClockParams,
    anchors: tuple[str, ...],
    zeta_ticks: np.ndarray,
    cols: tuple[ClockParams, ...] | None = None,
) -> ClockStream:
    """Return ``model`` as a stream over one SYNC table with columns ``anchors`` (K,).

    ``cols`` (K,): the Kalman clock's per-column parameters; without them its noise source
    must be a fixed one ("tcxo", "crystal", "manual"): "auto" identifies the oscillators
    from the whole table, which a stream has not seen (MethodError).
    """
    if model is ClockModel.TWO_SYNC:
        return TwoSyncStream(params, anchors, zeta_ticks)
    if model is ClockModel.LPS:
        return LpsStream(params, anchors, zeta_ticks)
    if model is ClockModel.RTS and params.backend is KfBackend.NUMPY and (
            cols is not None or params.noise is not NoiseSource.AUTO):
        return FixedLagRtsStream(params, cols or (fixed_params(params),) * len(anchors),
                                 anchors, zeta_ticks)
    if model is ClockModel.KF and params.backend is KfBackend.NUMPY:
        if cols is None:
            if params.noise is NoiseSource.AUTO:
                raise MethodError(
                    'clock.noise = "auto" identifies the oscillators from the whole log; '
                    "an incremental replay needs them given: a fixed noise source "
                    '("tcxo", "crystal", "manual") or per-column parameters'
                )
            cols = (fixed_params(params),) * len(anchors)
        return KfStream(params, cols, anchors, zeta_ticks)
    return WholeTableClock(CLOCK_MODELS[model][0], params, anchors, zeta_ticks)

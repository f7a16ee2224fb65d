"""Shared inputs and outputs of the clock models: SYNC tables in, sync-node times out.

Every clock model maps an anchor's local time of a reception to the sync node's
time base. Times are float64 ticks relative to an integer origin (exact for
integers below 2**53, about 4.5 years of ticks), so differences of nearby times
keep sub-picosecond resolution. A model sees the SYNCs as one table:

* ``t_tx_ticks`` (n,): the sync node's TX time of SYNC i, ticks since the first SYNC;
* ``rx_ticks`` (n, K): anchor k's local RX time of SYNC i, ticks since that
  anchor's own origin, NaN where anchor k did not hear SYNC i;
* ``zeta_ticks`` (K,): the flight time sync node -> anchor k (surveyed distance / c).

The offset of anchor k at SYNC i is ``rx_ticks[i, k] - (t_tx_ticks[i] + zeta_ticks[k])``:
its local clock minus the sync node's clock at the moment of reception.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.model.constants import TICK_S


class ClockStatus(enum.IntEnum):
    """Why a mapped time is missing (0 = mapped)."""

    OK = 0
    NO_RECEPTION = 1
    NOT_READY = 2
    STALE = 3
    UNRELIABLE = 4

    @property
    def label(self) -> str:
        """Return the status string used in estimates tables."""
        return _STATUS_LABELS[self]


_STATUS_LABELS = {
    ClockStatus.OK: "ok",
    ClockStatus.NO_RECEPTION: "no_reception",
    ClockStatus.NOT_READY: "clock_not_ready",
    ClockStatus.STALE: "clock_stale",
    ClockStatus.UNRELIABLE: "clock_unreliable",
}


class KfBackend(enum.StrEnum):
    """Implementation of the Kalman recursion: vectorised over anchors, or filterpy per anchor."""

    NUMPY = "numpy"
    FILTERPY = "filterpy"


class NoiseSource(enum.StrEnum):
    """Where the Kalman and RTS clocks take each anchor's oscillator noise from."""

    AUTO = "auto"  # identified per clock column from the log's SYNCs (workbench/clocks/noise.py)
    TCXO = "tcxo"  # RADIO.md's TCXO figures for every anchor
    CRYSTAL = "crystal"  # a plain crystal: 25x the TCXO's h0 and h-2 (5x its Allan deviation)
    MANUAL = "manual"  # the h0 and hm2 of the config


#: Oscillator presets: (h0, h-2). The crystal is the simulator's (RADIO.md: 3-10x worse).
NOISE_PRESETS: dict[NoiseSource, tuple[float, float]] = {
    NoiseSource.TCXO: (2e-19, 2e-20),
    NoiseSource.CRYSTAL: (5e-18, 5e-19),
}


@dataclass(frozen=True, slots=True)
class ClockParams:
    """Parameters of every clock model; each model reads the ones it needs.

    ``noise`` = "auto" (the default) identifies each anchor's oscillator from the log;
    the fixed figures below are RADIO.md's TCXO and 150 ps timestamp noise.
    """

    noise: NoiseSource = NoiseSource.AUTO
    #: SYNC receptions a clock column needs to be identified ("auto"); fewer: TCXO preset.
    noise_min_syncs: int = 50
    sigma_ts_ps: float = 150.0
    #: SYNC offset measurement variance = factor * sigma_ts^2 (anchor RX stamp + sync TX stamp).
    sync_var_factor: float = 2.0
    #: Oscillator white-FM coefficient h0 (s) and random-walk-FM coefficient h-2 (1/s).
    h0: float = 2e-19
    hm2: float = 2e-20
    #: The offset is a difference of two oscillators (anchor and sync node): their noises add.
    clock_pair_factor: float = 2.0
    #: Prior 1-sigma of the skew before the first SYNC pair (crystals up to +-20 ppm each).
    init_skew_sigma_ppm: float = 40.0
    #: SYNCs an anchor must have received before one of its receptions is mapped.
    min_syncs: int = 2
    #: A reception later than this after the anchor's last SYNC is not mapped.
    max_extrapolation_s: float = 2.0
    backend: KfBackend = KfBackend.NUMPY
    #: The smoothing clock in windows (``uwb-replay --stream``): a reception is mapped once
    #: the SYNCs of this long after it are in (a fixed-lag smoother), s.
    smooth_lag_s: float = 10.0
    #: Bitcraze LPS clock-ratio estimator (RADIO.md).
    lps_accept_ppm: float = 0.03
    lps_blend_old: float = 0.1
    lps_bucket_max: int = 4
    #: A reset candidate must be within this of 1 (two crystals of +-20 ppm: 40 ppm).
    lps_max_skew_ppm: float = 40.0
    lps_require_reliable: bool = True

    @property
    def sync_var_ticks2(self) -> float:
        """Return the variance of one SYNC offset measurement, ticks^2."""
        return self.sync_var_factor * (self.sigma_ts_ps * 1e-12 / TICK_S) ** 2

    @property
    def rx_var_ticks2(self) -> float:
        """Return the variance of one RX timestamp, ticks^2."""
        return (self.sigma_ts_ps * 1e-12 / TICK_S) ** 2


@dataclass(frozen=True, slots=True)
class SyncTable:
    """The SYNCs of a log, one row per SYNC, one column per anchor (see the module docstring)."""

    anchors: tuple[str, ...]
    t_tx_ticks: np.ndarray
    rx_ticks: np.ndarray
    zeta_ticks: np.ndarray
    t_ns: np.ndarray

    @property
    def n_anchors(self) -> int:
        """Return K, the number of anchor columns."""
        return len(self.anchors)

    def offsets_ticks(self) -> np.ndarray:
        """Return the measured offsets (n, K), ticks: local RX time - sync-node arrival time."""
        return self.rx_ticks - (self.t_tx_ticks[:, None] + self.zeta_ticks[None, :])


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """Receptions mapped to the sync node's time base.

    ``t_sync_ticks`` (n, K): the sync node's time of each reception, ticks since the
    first SYNC (NaN where unmapped); ``var_ticks2`` (n, K): variance of that time from
    the clock model; ``status`` (n, K) int8 :class:`ClockStatus`; ``trace``: one row
    per anchor per SYNC for plotting (:func:`trace_frame` columns).
    """

    t_sync_ticks: np.ndarray
    var_ticks2: np.ndarray
    status: np.ndarray
    trace: pd.DataFrame


def process_noise_ticks(dt_ticks: np.ndarray, params: ClockParams) -> np.ndarray:
    """Return Q (..., 2, 2) for state [offset_ticks, skew] over ``dt_ticks`` (RADIO.md).

    q1 = h0 / 2 (white FM: phase variance grows linearly), q2 = 2 pi^2 h-2 (random-walk FM),
    Q = [[q1 dt + q2 dt^3 / 3, q2 dt^2 / 2], [q2 dt^2 / 2, q2 dt]] with dt in seconds and the
    offset row scaled from seconds to ticks; both oscillators of the pair contribute.
    """
    dt_s = np.asarray(dt_ticks, dtype=float) * TICK_S
    q1, q2 = _noise_coefficients(params)
    q = np.empty(dt_s.shape + (2, 2))
    q[..., 0, 0] = (q1 * dt_s + q2 * dt_s**3 / 3.0) / TICK_S**2
    q[..., 0, 1] = q[..., 1, 0] = q2 * dt_s**2 / 2.0 / TICK_S
    q[..., 1, 1] = q2 * dt_s
    return q


def _noise_coefficients(params: ClockParams) -> tuple[float, float]:
    """Return (q1, q2) of :func:`process_noise_ticks`: white FM and random-walk FM."""
    q1 = params.clock_pair_factor * params.h0 / 2.0
    q2 = params.clock_pair_factor * 2.0 * math.pi**2 * params.hm2
    return q1, q2


def offset_noise_ticks2(dt_ticks: np.ndarray, params: ClockParams) -> np.ndarray:
    """Return Q[0, 0] (...,), ticks^2, of :func:`process_noise_ticks` over ``dt_ticks``."""
    dt_s = np.asarray(dt_ticks, dtype=float) * TICK_S
    q1, q2 = _noise_coefficients(params)
    return (q1 * dt_s + q2 * dt_s**3 / 3.0) / TICK_S**2


def offset_var_after_ticks2(p: np.ndarray, dt_ticks: np.ndarray, params: ClockParams) -> np.ndarray:
    """Return the offset variance (...,), ticks^2, of covariances ``p`` (..., 2, 2) after dt."""
    q00 = offset_noise_ticks2(dt_ticks, params)
    return p[..., 0, 0] + 2.0 * dt_ticks * p[..., 0, 1] + dt_ticks**2 * p[..., 1, 1] + q00


def trace_frame(
    syncs: SyncTable,
    skew: np.ndarray,
    resid_ticks: np.ndarray,
    innov_ticks: np.ndarray,
    sigma_offset_ticks: np.ndarray,
    sigma_skew: np.ndarray,
    accepted: np.ndarray | None = None,
) -> pd.DataFrame:
    """Return the clock trace: one row per anchor per received SYNC, for plotting.

    Inputs are (n, K) arrays over the SYNC table; rows where the anchor did not hear
    the SYNC are dropped. Columns: t_ns, anchor, clock_column (the column of the SYNC
    table: an anchor that rebooted has one per power-up), t_sync_s, skew_ppm,
    offset_resid_ns, innovation_ns, sigma_offset_ns, sigma_skew_ppm, accepted.
    """
    heard = ~np.isnan(syncs.rx_ticks)
    rows, cols = np.nonzero(heard)
    tick_ns = TICK_S * 1e9
    if accepted is None:
        accepted = heard
    return pd.DataFrame(
        {
            "t_ns": syncs.t_ns[rows].astype(np.int64),
            "anchor": pd.Categorical(
                np.asarray(syncs.anchors, dtype=object)[cols],
                categories=list(dict.fromkeys(syncs.anchors)),
            ),
            "clock_column": cols.astype(np.int64),
            "t_sync_s": syncs.t_tx_ticks[rows] * TICK_S,
            "skew_ppm": skew[rows, cols] * 1e6,
            "offset_resid_ns": resid_ticks[rows, cols] * tick_ns,
            "innovation_ns": innov_ticks[rows, cols] * tick_ns,
            "sigma_offset_ns": sigma_offset_ticks[rows, cols] * tick_ns,
            "sigma_skew_ppm": sigma_skew[rows, cols] * 1e6,
            "accepted": np.asarray(accepted, dtype=bool)[rows, cols],
        }
    )


def last_index_before(sorted_ticks: np.ndarray, query_ticks: np.ndarray) -> np.ndarray:
    """Return, per query, the index of the last ``sorted_ticks`` entry before it (-1: none)."""
    return np.searchsorted(sorted_ticks, query_ticks, side="left") - 1


def empty_estimate(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_sync_ticks, var_ticks2, status) arrays of ``shape`` for a model to fill."""
    t = np.full(shape, np.nan)
    v = np.full(shape, np.nan)
    s = np.full(shape, ClockStatus.NO_RECEPTION, dtype=np.int8)
    return t, v, s

"""Time of flight and range from the six timestamps of a tag-initiated exchange (RADIO.md).

A tag sends POLL, the anchor answers RESP, the tag sends FINAL carrying its own
three times. Round (R) and reply (D) intervals, each in its own node's clock:

    R_A = resp_rx - poll_tx    (tag)       D_A = final_tx - resp_rx   (tag)
    R_B = final_rx - resp_tx   (anchor)    D_B = resp_tx - poll_rx    (anchor)

every difference taken modulo 2^40 ticks. With node k's clock running at
(1 + e_k), the estimators and their first-order clock-drift errors are

    single-sided       (R_A - D_B) / 2                     T_f e_A + D_B (e_A - e_B) / 2
    symmetric DS       (R_A - D_B + R_B - D_A) / 4         (e_A - e_B)(D_B - D_A) / 4
    asymmetric DS      (R_A R_B - D_A D_B) / (sum of 4)    T_f (e_A + e_B) / 2

(the symmetric scheme also carries T_f (e_A + e_B) / 2, negligible beside the
reply-time term). Everything here is vectorized over numpy columns.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from workbench.model.constants import TICK_M, TS_MASK, TS_WRAP
from workbench.model.errors import TwrError

#: Intervals longer than this are not part of one exchange (a bad match or a corrupt timestamp).
MAX_INTERVAL_TICKS: int = TS_WRAP // 16


class Scheme(enum.StrEnum):
    """A TWR time-of-flight estimator."""

    SINGLE = "ss"
    SYMMETRIC = "sds"
    ASYMMETRIC = "ads"


@dataclass(frozen=True, slots=True)
class Intervals:
    """Round and reply intervals of n exchanges, each (n,) in ticks of its own node's clock."""

    round_a: np.ndarray
    reply_a: np.ndarray
    round_b: np.ndarray
    reply_b: np.ndarray


def ts_diff_ticks(later: np.ndarray, earlier: np.ndarray) -> np.ndarray:
    """Return (later - earlier) modulo 2^40 as int64 ticks, for raw 40-bit timestamps."""
    a = np.asarray(later, dtype=np.int64)
    b = np.asarray(earlier, dtype=np.int64)
    return (a - b) & TS_MASK


def exchange_intervals(
    poll_tx: np.ndarray,
    resp_rx: np.ndarray,
    final_tx: np.ndarray,
    poll_rx: np.ndarray,
    resp_tx: np.ndarray,
    final_rx: np.ndarray,
) -> Intervals:
    """Return the intervals of exchanges given their six raw 40-bit timestamps (n,) each.

    The first three are the tag's clock, the last three the anchor's.
    """
    return Intervals(
        round_a=ts_diff_ticks(resp_rx, poll_tx),
        reply_a=ts_diff_ticks(final_tx, resp_rx),
        round_b=ts_diff_ticks(final_rx, resp_tx),
        reply_b=ts_diff_ticks(resp_tx, poll_rx),
    )


def tof_single_sided(round_a: np.ndarray, reply_b: np.ndarray) -> np.ndarray:
    """Return the single-sided time of flight (R_A - D_B) / 2, float64, in the inputs' unit."""
    return np.asarray(np.asarray(round_a) - np.asarray(reply_b), dtype=np.float64) / 2.0


def tof_symmetric(
    round_a: np.ndarray, reply_a: np.ndarray, round_b: np.ndarray, reply_b: np.ndarray
) -> np.ndarray:
    """Return the symmetric double-sided time of flight (R_A - D_B + R_B - D_A) / 4, float64."""
    x = np.asarray(round_a) - np.asarray(reply_b)
    y = np.asarray(round_b) - np.asarray(reply_a)
    return (np.asarray(x, dtype=np.float64) + np.asarray(y, dtype=np.float64)) / 4.0


def tof_asymmetric(
    round_a: np.ndarray, reply_a: np.ndarray, round_b: np.ndarray, reply_b: np.ndarray
) -> np.ndarray:
    """Return the asymmetric double-sided time of flight, float64, in the inputs' unit.

    (R_A R_B - D_A D_B) / (R_A + R_B + D_A + D_B), with the numerator written as
    (R_A - D_B) R_B + (R_B - D_A) D_B: the two big products of the textbook form
    cancel to a few parts in 1e8, the rewritten form loses nothing in float64.
    """
    ra, da, rb, db = (np.asarray(v) for v in (round_a, reply_a, round_b, reply_b))
    x = np.asarray(ra - db, dtype=np.float64)
    y = np.asarray(rb - da, dtype=np.float64)
    rb_f = np.asarray(rb, dtype=np.float64)
    db_f = np.asarray(db, dtype=np.float64)
    total = (
        np.asarray(ra, dtype=np.float64)
        + rb_f
        + np.asarray(da, dtype=np.float64)
        + db_f
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        return (x * rb_f + y * db_f) / total


def tof_ticks(iv: Intervals, scheme: Scheme | str = Scheme.ASYMMETRIC) -> np.ndarray:
    """Return the time of flight (n,) in ticks by ``scheme``; NaN where an interval is implausible.

    An interval above :data:`MAX_INTERVAL_TICKS` (about 1 s) means the six timestamps do
    not belong to one exchange.
    """
    try:
        s = Scheme(scheme)
    except ValueError:
        raise TwrError(f"unknown ranging scheme {scheme!r}; use one of ss, sds, ads") from None
    if s is Scheme.SINGLE:
        tof = tof_single_sided(iv.round_a, iv.reply_b)
    elif s is Scheme.SYMMETRIC:
        tof = tof_symmetric(iv.round_a, iv.reply_a, iv.round_b, iv.reply_b)
    else:
        tof = tof_asymmetric(iv.round_a, iv.reply_a, iv.round_b, iv.reply_b)
    stacked = np.stack([iv.round_a, iv.reply_a, iv.round_b, iv.reply_b])
    bad = (stacked > MAX_INTERVAL_TICKS).any(axis=0)
    return np.where(bad, np.nan, tof)


def twr_range_m(
    poll_tx: np.ndarray,
    resp_rx: np.ndarray,
    final_tx: np.ndarray,
    poll_rx: np.ndarray,
    resp_tx: np.ndarray,
    final_rx: np.ndarray,
    scheme: Scheme | str = Scheme.ASYMMETRIC,
) -> np.ndarray:
    """Return ranges (n,) in metres from raw timestamps (n,) each; NaN for implausible exchanges."""
    iv = exchange_intervals(poll_tx, resp_rx, final_tx, poll_rx, resp_tx, final_rx)
    return tof_ticks(iv, scheme) * TICK_M

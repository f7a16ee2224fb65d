"""The method catalogue: every method's name and one line on what it is, in listing order.

The registry (:mod:`workbench.pipelines.registry`) gives each name its stages and defaults;
this module holds only text, so ``uwb-replay --list-methods`` and a misspelt ``--method``
answer without loading the numeric stack.
"""

from __future__ import annotations

#: (name, summary) of every method, in the order ``--list-methods`` prints them.
CATALOG: tuple[tuple[str, str], ...] = (
    ("tdoa",
     "two-SYNC skew + least squares: the paper's 'no filter'"),
    ("tdoa-kf",
     "Kalman clock [offset, skew] + least squares: the paper's 'with filter'"),
    ("tdoa-kf-trf",
     "Kalman clock + scipy least_squares TRF per fix (reference for tdoa-kf; slow)"),
    ("tdoa-rts",
     "RTS-smoothed clock (SYNCs on both sides, offline) + least squares"),
    ("tdoa-lps",
     "Bitcraze LPS clock-ratio estimator + least squares (peer baseline)"),
    ("tdoa-chan",
     "Kalman clock + Chan & Ho closed form"),
    ("tdoa-meas",
     "logged TDoA differences: windowed pairs per tag, soft-L1 TRF, gated"),
    ("tdoa-track",
     "Kalman clock + EKF over single TDoA pairs (whitened per frame), Huber, gated"),
    ("tdoa-smooth",
     "RTS-smoothed clock + EKF over single TDoA pairs, forward and backward, fused (offline)"),
    ("tdoa-meas-track",
     "logged TDoA differences: EKF over single samples, Huber, gated"),
    ("tdoa-meas-smooth",
     "logged TDoA differences: EKF over single samples, forward and backward, fused (offline)"),
    ("twr-closed",
     "DS-TWR ranges, closed-form trilateration (3 anchors 2-D; linear least squares with "
     "more)"),
    ("twr-powell",
     "DS-TWR ranges, Powell on the range cost; two-anchor mode with bounds and history"),
    ("twr-bfgs",
     "DS-TWR ranges, BFGS on the range cost; two-anchor mode with history"),
    ("twr-lsq",
     "DS-TWR ranges, least squares (TRF) on the range cost; two-anchor mode with bounds and "
     "history"),
    ("twr-ekf",
     "DS-TWR or logged ranges, constant-velocity EKF over single ranges with the tag's range"
     " bias, Huber-weighted and gated"),
    ("twr-smooth",
     "DS-TWR or logged ranges, the twr-ekf track RTS-smoothed over the whole log (offline)"),
    ("twr-meas",
     "logged ranges (imported data): each anchor's latest range in a window, batched least "
     "squares"),
)

#: Method name -> its one-line summary.
SUMMARIES: dict[str, str] = dict(CATALOG)


def listing() -> str:
    """Return one line per method: its name, padded, and its summary."""
    width = max(len(name) for name, _ in CATALOG)
    return "\n".join(f"{name:<{width}}  {summary}" for name, summary in CATALOG)

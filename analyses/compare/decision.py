"""The regression decision: gated metrics, tolerances, the block bootstrap, and verdicts.

Per gated metric, the change (new - baseline) gets a bootstrap interval: paired frames
are resampled together in circular blocks (block length from the autocorrelation of the
per-fix differences: clock-model errors persist over many fixes, and resampling them as
if independent would make the interval too narrow). A metric regresses when its change
is worse than the tolerance *and* the interval excludes no change; noise alone moves the
change inside the interval. Logs without truth are gated on the fixes' residuals and the
availability (:data:`NO_TRUTH_GATES`).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from analyses.compare.tolerance import Tolerance
from analyses.metrics.accuracy import cep_m, mean_m, median_m, pct_within, rmse_m


@dataclass(frozen=True)
class Gate:
    """A gated metric: the per-frame column it reads, its statistic, and which way is better."""

    name: str
    column: str
    stat: Callable[[np.ndarray], float]
    higher_is_better: bool
    unit: str
    #: Over every frame (no fix = missing) rather than over the fixes both runs have.
    frames: bool = False


def _pct_true(ok: np.ndarray) -> float:
    return 100.0 * float(np.mean(ok)) if len(ok) else math.nan


TRUTH_GATES = (
    Gate("rmse_m", "err_m", rmse_m, False, "m"),
    Gate("mean_m", "err_m", mean_m, False, "m"),
    Gate("cep50_m", "err_m", median_m, False, "m"),
    Gate("cep95_m", "err_m", lambda e: cep_m(e, 95.0), False, "m"),
    Gate("within_10cm_pct", "err_m", lambda e: pct_within(e, 0.10), True, "%", frames=True),
    Gate("within_20cm_pct", "err_m", lambda e: pct_within(e, 0.20), True, "%", frames=True),
    Gate("availability_pct", "ok", _pct_true, True, "%", frames=True),
)
NO_TRUTH_GATES = (
    Gate("residual_median_m", "residual_rms_m", median_m, False, "m"),
    Gate("residual_mean_m", "residual_rms_m", mean_m, False, "m"),
    Gate("availability_pct", "ok", _pct_true, True, "%", frames=True),
)


class Verdict(enum.StrEnum):
    """The outcome of one gated metric."""

    SAME = "same"  # within tolerance, or not distinguishable from no change
    IMPROVED = "improved"
    REGRESSED = "regressed"
    FAILED = "failed"  # the run failed on a log the baseline has
    MISSING = "missing"  # a baseline entry that no run of this comparison matches
    UNDECIDED = "undecided"  # too few values on one side to compute the metric


def block_length(diff: np.ndarray) -> int:
    """Return the bootstrap block length of a series (n,): twice its integrated autocorrelation
    time.

    At least n^(1/3) (the usual rate for a block bootstrap of a mean), at most n/4;
    non-finite values are left out. The autocorrelation is summed up to its first
    non-positive lag.
    """
    d = np.asarray(diff, dtype=float)
    d = d[np.isfinite(d)]
    n = len(d)
    x = d - d.mean() if n else d
    var = float(x @ x)
    if n < 8 or var <= 0:
        return 1
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec), 2 * n)[:n] / var
    negative = np.flatnonzero(acf[1:] <= 0)
    k0 = int(negative[0]) + 1 if negative.size else n
    tau = 1.0 + 2.0 * float(acf[1:k0].sum())
    return int(min(max(math.ceil(2.0 * tau), math.ceil(n ** (1 / 3))), max(1, n // 4)))


def _resample(n: int, block: int, rng: np.random.Generator) -> np.ndarray:
    """Return n indices of a circular block bootstrap of 0..n-1."""
    starts = rng.integers(0, n, -(-n // block))
    return ((starts[:, None] + np.arange(block)) % n).ravel()[:n]


def bootstrap_interval(
    base: np.ndarray, new: np.ndarray, stat: Callable[[np.ndarray], float], *, paired: bool,
    block: int, n_boot: int, confidence: float, rng: np.random.Generator,
) -> tuple[float, float, float]:
    """Return (stat(new) - stat(base), low, high): the change and its bootstrap interval.

    Paired: ``base`` and ``new`` (n,) are the same frames, resampled together; unpaired:
    each side is resampled on its own (each with block length ``block``).
    """
    delta = stat(new) - stat(base)
    if not math.isfinite(delta):
        return delta, math.nan, math.nan
    if paired and np.array_equal(base, new, equal_nan=True):
        return 0.0, 0.0, 0.0  # every resample of identical pairs changes nothing
    boots = np.empty(n_boot)
    for b in range(n_boot):
        if paired:
            i = _resample(len(base), block, rng)
            boots[b] = stat(new[i]) - stat(base[i])
        else:
            boots[b] = (stat(new[_resample(len(new), block, rng)])
                        - stat(base[_resample(len(base), block, rng)]))
    tail = 50.0 * (1.0 - confidence)
    low, high = np.nanpercentile(boots, [tail, 100.0 - tail])
    return delta, float(low), float(high)


def decide(delta: float, low: float, high: float, threshold: float, higher_is_better: bool
           ) -> Verdict:
    """Return the verdict: worse beyond ``threshold`` with the interval excluding 0 regresses."""
    if not (math.isfinite(delta) and math.isfinite(low) and math.isfinite(high)):
        return Verdict.UNDECIDED
    worse, lo, hi = (-delta, -high, -low) if higher_is_better else (delta, low, high)
    if worse > threshold and lo > 0:
        return Verdict.REGRESSED
    if worse < -threshold and hi < 0:
        return Verdict.IMPROVED
    return Verdict.SAME


__all__ = ["NO_TRUTH_GATES", "TRUTH_GATES", "Gate", "Tolerance", "Verdict", "block_length",
           "bootstrap_interval", "decide"]

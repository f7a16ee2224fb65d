"""Fix epochs from a ranges table: ranges arrive one anchor at a time.

Every arriving range opens an epoch of its tag at its host time; the epoch holds
each anchor's latest range of that tag no older than ``window_ns`` (the arriving
one included). A per-column forward fill over the time-sorted rows does it for
the whole log at once.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.model.errors import TwrError

log = logging.getLogger(__name__)

#: Default epoch window: a full round over a handful of anchors at 10 Hz.
DEFAULT_WINDOW_NS: int = 150_000_000
_RANGE_COLUMNS = ("t_ns", "tag", "anchor", "range_m", "var_m2")


@dataclass(frozen=True, slots=True)
class Epochs:
    """n epochs over K anchors.

    t_ns (n,) int64 host time of the arriving range; tag (n,) str; anchors (K,) ids in
    column order; range_m and var_m2 (n, K), NaN where the anchor has no range in the
    window; age_ns (n, K) int64 age of each range at t_ns (-1 where none); trigger (n,)
    column of the arriving range; seq (n,) its exchange sequence number (-1 when the
    ranges table has none); dropped: ranges refused as non-finite or negative.
    """

    t_ns: np.ndarray
    tag: np.ndarray
    anchors: tuple[str, ...]
    range_m: np.ndarray
    var_m2: np.ndarray
    age_ns: np.ndarray
    trigger: np.ndarray
    seq: np.ndarray
    dropped: int = 0

    def __len__(self) -> int:
        return len(self.t_ns)

    def select(self, rows: np.ndarray) -> Epochs:
        """Return the epochs at ``rows`` (an index or boolean mask)."""
        return Epochs(
            self.t_ns[rows], self.tag[rows], self.anchors, self.range_m[rows],
            self.var_m2[rows], self.age_ns[rows], self.trigger[rows], self.seq[rows],
            self.dropped,
        )

    def arriving(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (range_m, var_m2) (n,) of the range that opened each epoch."""
        i = np.arange(len(self.t_ns))
        return self.range_m[i, self.trigger], self.var_m2[i, self.trigger]


def check_ranges(ranges: pd.DataFrame, anchors: Sequence[str]) -> pd.DataFrame:
    """Return the usable rows of a ranges table, sorted by t_ns.

    Raises TwrError when a column is missing or a range names an anchor outside
    ``anchors``; drops (and logs) NaN, infinite and negative ranges.
    """
    missing = [c for c in _RANGE_COLUMNS if c not in ranges.columns]
    if missing:
        raise TwrError(f"ranges table lacks column(s) {', '.join(missing)}")
    names = ranges["anchor"].astype(str)
    unknown = sorted(set(names.unique()) - set(anchors))
    if unknown:
        raise TwrError(
            f"ranges from anchor(s) {', '.join(unknown)} not in the survey "
            f"(surveyed anchors: {', '.join(anchors) or 'none'}); add them to the survey"
        )
    r = ranges["range_m"].to_numpy(np.float64)
    v = ranges["var_m2"].to_numpy(np.float64)
    good = np.isfinite(r) & (r >= 0) & (np.isfinite(v) | np.isnan(v))
    if (~good).any():
        log.warning("epochs: dropped %d non-finite or negative ranges", int((~good).sum()))
    return ranges[good].sort_values("t_ns", kind="stable").reset_index(drop=True)


def _fill_latest(col: np.ndarray, n: int, k: int) -> np.ndarray:
    """Return, per row and column, the index of the latest row <= it that set that column (-1)."""
    last = np.full((n, k), -1, dtype=np.int64)
    last[np.arange(n), col] = np.arange(n)
    return np.maximum.accumulate(last, axis=0)


def build_epochs(
    ranges: pd.DataFrame,
    anchors: Sequence[str],
    *,
    window_ns: int = DEFAULT_WINDOW_NS,
    default_var_m2: float = 0.05**2,
) -> Epochs:
    """Return the epochs of every tag in ``ranges`` (t_ns, tag, anchor, range_m, var_m2).

    A NaN ``var_m2`` takes ``default_var_m2``. Epochs are ordered by time, tags interleaved.
    """
    if window_ns <= 0:
        raise TwrError(f"window_ns must be positive, got {window_ns}")
    anchors = tuple(anchors)
    if not anchors:
        raise TwrError("no anchors: the survey lists none")
    df = check_ranges(ranges, anchors)
    dropped = len(ranges) - len(df)
    col_of = {a: i for i, a in enumerate(anchors)}
    col = df["anchor"].astype(str).map(col_of).to_numpy(np.int64)
    t = df["t_ns"].to_numpy(np.int64)
    rng = df["range_m"].to_numpy(np.float64)
    var = df["var_m2"].to_numpy(np.float64)
    var = np.where(np.isnan(var), default_var_m2, var)
    tags = df["tag"].astype(str).to_numpy(object)
    n, k = len(df), len(anchors)
    out_r, out_v = np.full((n, k), np.nan), np.full((n, k), np.nan)
    out_age = np.full((n, k), -1, dtype=np.int64)
    for tag in pd.unique(tags):
        rows = np.flatnonzero(tags == tag)
        src = _fill_latest(col[rows], len(rows), k)
        have = src >= 0
        idx = rows[np.where(have, src, 0)]
        age = t[rows][:, None] - t[idx]
        use = have & (age <= window_ns)
        out_r[rows] = np.where(use, rng[idx], np.nan)
        out_v[rows] = np.where(use, var[idx], np.nan)
        out_age[rows] = np.where(use, age, -1)
    seq = df["seq"].to_numpy(np.int64) if "seq" in df.columns else np.full(n, -1, dtype=np.int64)
    return Epochs(t, tags, anchors, out_r, out_v, out_age, col, seq, dropped)

"""Fix epochs from a ranges table: ranges arrive one anchor at a time.

Every arriving range opens an epoch of its tag at its host time; the epoch holds
each anchor's latest range of that tag no older than ``window_ns`` (the arriving
one included). A per-column forward fill over the time-sorted rows does it for
a window at once; :class:`EpochBuilder` carries each tag's latest range per anchor
from one window to the next, and the whole log is one window.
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
    The whole table is :class:`EpochBuilder` fed one window.
    """
    return EpochBuilder(anchors, window_ns=window_ns, default_var_m2=default_var_m2).push(ranges)


@dataclass
class _Latest:
    """One tag's latest range per anchor column: host time (-1: none), range, variance."""

    t_ns: np.ndarray
    range_m: np.ndarray
    var_m2: np.ndarray

    @classmethod
    def empty(cls, k: int) -> _Latest:
        return cls(np.full(k, -1, dtype=np.int64), np.full(k, np.nan), np.full(k, np.nan))


class EpochBuilder:
    """Fix epochs window by window: each tag's latest range per anchor is carried, so an
    epoch early in a window still holds the ranges of the window before (the same epochs
    as :func:`build_epochs` over the whole table)."""

    def __init__(self, anchors: Sequence[str], *, window_ns: int = DEFAULT_WINDOW_NS,
                 default_var_m2: float = 0.05**2) -> None:
        if window_ns <= 0:
            raise TwrError(f"window_ns must be positive, got {window_ns}")
        self.anchors = tuple(anchors)
        if not self.anchors:
            raise TwrError("no anchors: the survey lists none")
        self.window_ns, self.default_var_m2 = int(window_ns), default_var_m2
        self._col_of = {a: i for i, a in enumerate(self.anchors)}
        self._latest: dict[str, _Latest] = {}

    def push(self, ranges: pd.DataFrame) -> Epochs:
        """Return the epochs of this window's ranges (later than the windows' before)."""
        df = check_ranges(ranges, self.anchors)
        dropped = len(ranges) - len(df)
        col = df["anchor"].astype(str).map(self._col_of).to_numpy(np.int64)
        t = df["t_ns"].to_numpy(np.int64)
        rng = df["range_m"].to_numpy(np.float64)
        var = df["var_m2"].to_numpy(np.float64)
        var = np.where(np.isnan(var), self.default_var_m2, var)
        tags = df["tag"].astype(str).to_numpy(object)
        n, k = len(df), len(self.anchors)
        out_r, out_v = np.full((n, k), np.nan), np.full((n, k), np.nan)
        out_age = np.full((n, k), -1, dtype=np.int64)
        for tag in pd.unique(tags):
            rows = np.flatnonzero(tags == tag)
            last = self._latest.setdefault(tag, _Latest.empty(k))
            src = _fill_latest(col[rows], len(rows), k)
            here = src >= 0
            idx = rows[np.where(here, src, 0)]
            t_src = np.where(here, t[idx], last.t_ns)
            have = here | (last.t_ns >= 0)
            age = t[rows][:, None] - t_src
            use = have & (age <= self.window_ns)
            out_r[rows] = np.where(use, np.where(here, rng[idx], last.range_m), np.nan)
            out_v[rows] = np.where(use, np.where(here, var[idx], last.var_m2), np.nan)
            out_age[rows] = np.where(use, age, -1)
            newest = here[-1]
            last.t_ns = np.where(newest, t_src[-1], last.t_ns)
            last.range_m = np.where(newest, rng[idx[-1]], last.range_m)
            last.var_m2 = np.where(newest, var[idx[-1]], last.var_m2)
        seq = (df["seq"].to_numpy(np.int64) if "seq" in df.columns
               else np.full(n, -1, dtype=np.int64))
        return Epochs(t, tags, self.anchors, out_r, out_v, out_age, col, seq, dropped)

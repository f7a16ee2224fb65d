"""Epochs from one-at-a-time ranges: each anchor's latest range within the window."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from workbench.epochs.twr import build_epochs
from workbench.model.errors import TwrError

MS = 1_000_000


def _ranges(rows: list[tuple[int, str, str, float]]) -> pd.DataFrame:
    t, tag, anchor, r = zip(*rows)
    return pd.DataFrame({"t_ns": np.array(t, dtype=np.int64), "tag": pd.Categorical(tag),
                         "anchor": pd.Categorical(anchor), "range_m": r,
                         "var_m2": np.full(len(t), 0.01)})


def test_each_epoch_holds_the_latest_range_of_each_anchor_within_the_window() -> None:
    df = _ranges([(0, "T1", "A1", 1.0), (10 * MS, "T1", "A2", 2.0), (20 * MS, "T1", "A1", 1.1),
                  (130 * MS, "T1", "A3", 3.0)])
    ep = build_epochs(df, ["A1", "A2", "A3"], window_ns=115 * MS)
    want = [[1.0, np.nan, np.nan], [1.0, 2.0, np.nan], [1.1, 2.0, np.nan], [1.1, np.nan, 3.0]]
    np.testing.assert_array_equal(ep.range_m, want)  # A2 at 10 ms is 120 ms old at 130 ms
    assert ep.age_ns[3].tolist() == [110 * MS, -1, 0]
    assert ep.trigger.tolist() == [0, 1, 0, 2]
    np.testing.assert_array_equal(ep.arriving()[0], [1.0, 2.0, 1.1, 3.0])


def test_tags_do_not_share_ranges() -> None:
    df = _ranges([(0, "T1", "A1", 1.0), (5 * MS, "T2", "A2", 2.0), (9 * MS, "T1", "A2", 2.5)])
    ep = build_epochs(df, ["A1", "A2"], window_ns=100 * MS)
    np.testing.assert_array_equal(ep.range_m, [[1.0, np.nan], [np.nan, 2.0], [1.0, 2.5]])
    assert ep.tag.tolist() == ["T1", "T2", "T1"]


def test_unsorted_input_is_sorted_by_time() -> None:
    df = _ranges([(20 * MS, "T1", "A2", 2.0), (0, "T1", "A1", 1.0)])
    ep = build_epochs(df, ["A1", "A2"])
    assert ep.t_ns.tolist() == [0, 20 * MS]
    np.testing.assert_array_equal(ep.range_m[1], [1.0, 2.0])


def test_nan_and_negative_ranges_are_dropped_and_counted() -> None:
    df = _ranges([(0, "T1", "A1", np.nan), (1, "T1", "A2", -0.5), (2, "T1", "A1", 1.0)])
    ep = build_epochs(df, ["A1", "A2"])
    assert len(ep) == 1 and ep.dropped == 2


def test_a_range_from_an_anchor_missing_from_the_survey_is_an_error() -> None:
    df = _ranges([(0, "T1", "A1", 1.0), (1, "T1", "A9", 2.0)])
    with pytest.raises(TwrError, match="anchor.*A9 not in the survey"):
        build_epochs(df, ["A1", "A2"])


def test_missing_columns_and_bad_window_are_errors() -> None:
    df = _ranges([(0, "T1", "A1", 1.0)])
    with pytest.raises(TwrError, match="lacks column.*var_m2"):
        build_epochs(df.drop(columns=["var_m2"]), ["A1"])
    with pytest.raises(TwrError, match="window_ns must be positive"):
        build_epochs(df, ["A1"], window_ns=0)
    with pytest.raises(TwrError, match="no anchors"):
        build_epochs(df, [])

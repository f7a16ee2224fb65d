"""Pipeline output helpers: the per-pair measurement table, categorical columns, and a track's
snapshot fixes through the concatenation of time bases."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from workbench.pipelines.output import (
    PipelineOutput,
    concat_outputs,
    measurement_frame,
    snapshot_fixes,
    str_categorical,
)
from workbench.solvers.fixes import FixBatch, FixStatus


@pytest.mark.parametrize(
    "values",
    [
        np.array(["T2", "T10", "T2", "T1"], dtype=object),
        np.array(["ok", "clock_stale", "ok", "ok", "singular_geometry"], dtype="<U20"),
        np.array([f"s{i % 23}" for i in range(200)]),  # more distinct strings than the fast path
        np.array(["é", "e", "Z", "", "z"]),
        np.array([1, "1", None, np.nan, 1.0], dtype=object),  # equal values that print apart
        np.array([3, -1, 3, 7]),
        np.array([True, False, True]),
        np.array([2.5, -0.0, 0.0]),
        np.array([], dtype=object),
    ],
)
def test_str_categorical_equals_the_categorical_of_the_str_values(values: np.ndarray) -> None:
    got = pd.Series(str_categorical(values))
    pd.testing.assert_series_equal(got, pd.Series(pd.Categorical(values.astype(str))))


def test_measurement_frame_lists_the_pairs_of_each_fix_without_padding() -> None:
    pair_a = np.array([[0, 0, -1], [1, 2, 2]])
    pair_b = np.array([[1, 2, -1], [0, 0, 1]])
    dd = np.array([[0.5, -1.0, np.nan], [2.0, 3.0, 4.0]])
    gated = np.array([[False, True, False], [False, False, True]])
    # clock columns 1 and 2 are one anchor (B rebooted): both name it
    df = measurement_frame(("A", "B", "B"), pair_a, pair_b, dd, dd / 10, gated, dd - 0.1)
    assert df["fix"].tolist() == [0, 0, 1, 1, 1]
    assert df["anchor_a"].tolist() == ["A", "A", "B", "B", "B"]
    assert df["anchor_b"].tolist() == ["B", "B", "A", "A", "B"]
    assert list(df["anchor_a"].cat.categories) == ["A", "B"]
    np.testing.assert_array_equal(df["ddiff_m"], [0.5, -1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(df["sigma_m"], [0.05, -0.1, 0.2, 0.3, 0.4])
    assert df["gated"].tolist() == [False, True, False, False, True]
    np.testing.assert_allclose(df["residual_m"], [0.4, -1.1, 1.9, 2.9, 3.9])


def _output(t_ns: list[int], status: list[str]) -> PipelineOutput:
    n = len(t_ns)
    xyz = np.arange(3.0 * n).reshape(n, 3)
    fixes = FixBatch(xyz, np.tile(np.eye(3), (n, 1, 1)), np.zeros(n), np.full(n, 4),
                     np.array(status, dtype="<U20"))
    meas = measurement_frame(("A", "B"), np.zeros((n, 1), int), np.ones((n, 1), int),
                             np.zeros((n, 1)), np.ones((n, 1)), np.zeros((n, 1), bool),
                             np.zeros((n, 1)))
    return PipelineOutput(3, np.array(t_ns), np.full(n, "T1", dtype=object), np.arange(n), fixes,
                          np.full(n, 4), meas, pd.DataFrame(), {})


def test_snapshot_fixes_keep_the_accepted_fixes_through_concatenation() -> None:
    ok, bad = FixStatus.OK.value, FixStatus.TOO_FEW_MEASUREMENTS.value
    first, second = _output([10, 20, 30], [ok, bad, ok]), _output([40, 50], [bad, ok])
    kept = snapshot_fixes(first)
    assert kept.t_ns.tolist() == [10, 30] and kept.fixes.ok.all()
    np.testing.assert_array_equal(kept.fixes.xyz_m, first.fixes.xyz_m[[0, 2]])
    parts = [replace(o, snapshots=snapshot_fixes(o)) for o in (first, second)]
    both = concat_outputs(parts, 3)
    assert len(both.t_ns) == 5  # the track rows
    assert both.snapshots is not None and both.snapshots.t_ns.tolist() == [10, 30, 50]
    assert concat_outputs([first, parts[1]], 3).snapshots is None  # not every part has them

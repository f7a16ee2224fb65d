"""The fix message: one strict-JSON object per row of an estimates table (docs/recording.md)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd
import pytest

from tests.support.estimates import seeded_estimates
from workbench.live import fixes
from workbench.live.errors import FixTableError
from workbench.live.fixes import MESSAGE_KEYS, encode_fixes, fix_messages
from workbench.pipelines.output import VELOCITY_COLUMNS


def _strict(name: str) -> Any:
    raise ValueError(f"not strict JSON: {name}")


def _decoded(estimates: pd.DataFrame) -> list[dict[str, Any]]:
    return [json.loads(f.payload, parse_constant=_strict) for f in encode_fixes(estimates)]


def _nan_to_none(values: np.ndarray) -> list[Any]:
    return [None if not np.isfinite(v) else float(v) for v in values]


def test_each_row_becomes_one_message_with_the_tables_values_in_3d() -> None:
    est = seeded_estimates(240, seed=1)
    got = _decoded(est)
    assert len(got) == len(est)
    assert [tuple(m) for m in got] == [MESSAGE_KEYS] * len(est)
    for m, (_, row) in zip(got, est.iterrows(), strict=True):
        assert (m["tag"], m["method"], m["status"]) == (row["tag"], row["method"], row["status"])
        assert (m["t_ns"], m["seq"], m["n_anchors"]) == (row["t_ns"], row["seq"], row["n_anchors"])
        assert m["t_s"] == row["t_ns"] / 1e9
        # floats survive the JSON round trip exactly; NaN (a rejected fix) becomes null
        assert m["position_m"] == _nan_to_none(row[["x_m", "y_m", "z_m"]].to_numpy(float))
        cov = np.array(
            [
                [row["cov_xx_m2"], row["cov_xy_m2"], row["cov_xz_m2"]],
                [row["cov_xy_m2"], row["cov_yy_m2"], row["cov_yz_m2"]],
                [row["cov_xz_m2"], row["cov_yz_m2"], row["cov_zz_m2"]],
            ]
        )
        assert m["cov_m2"] == [_nan_to_none(r) for r in cov]
        assert m["residual_rms_m"] == row["residual_rms_m"]
    rejected = est["status"] != "ok"
    assert rejected.any() and (~rejected).any()
    assert all(m["position_m"] == [None] * 3 for m, r in zip(got, rejected, strict=True) if r)


def test_a_2d_fix_has_a_3x3_covariance_whose_z_terms_are_null() -> None:
    est = seeded_estimates(30, dims=2, seed=2)
    assert "cov_zz_m2" not in est.columns
    for m, (_, row) in zip(_decoded(est), est.iterrows(), strict=True):
        if row["status"] != "ok":
            continue
        assert m["position_m"] == [row["x_m"], row["y_m"], None]
        assert m["cov_m2"] == [
            [row["cov_xx_m2"], row["cov_xy_m2"], None],
            [row["cov_xy_m2"], row["cov_yy_m2"], None],
            [None, None, None],
        ]


def test_track_methods_add_the_velocity_and_snapshot_methods_do_not() -> None:
    tracked = seeded_estimates(20, velocity=True, seed=3)
    for m, v in zip(_decoded(tracked), tracked[list(VELOCITY_COLUMNS)].to_numpy(), strict=True):
        assert tuple(m) == (*MESSAGE_KEYS, "velocity_mps")
        assert m["velocity_mps"] == v.tolist()
    assert all("velocity_mps" not in m for m in _decoded(seeded_estimates(20, seed=3)))


def test_the_standard_library_and_orjson_write_the_same_messages(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    est = seeded_estimates(60, dims=2, velocity=True, seed=4)
    default = _decoded(est)
    monkeypatch.setattr(fixes, "orjson", None)
    assert _decoded(est) == default == fix_messages(est)
    assert all(b" " not in f.payload for f in encode_fixes(est))  # compact


def test_topics_come_from_each_rows_tag_and_method() -> None:
    est = seeded_estimates(6, method="tdoa-kf:wide", tags=("A", "B"), seed=5)
    pairs = [(f.tag, f.method) for f in encode_fixes(est)]
    assert pairs == [("A", "tdoa-kf:wide"), ("B", "tdoa-kf:wide")] * 3


def test_plain_string_columns_and_unused_categories_read_the_same() -> None:
    est = seeded_estimates(12, seed=6)
    plain = est.astype({"tag": str, "method": str, "status": str})
    sliced = est.iloc[:1]  # keeps the categories of T2 and T3, unused
    assert _decoded(plain) == _decoded(est)
    assert _decoded(sliced)[0]["tag"] == "T1"


def test_an_empty_table_gives_no_messages() -> None:
    assert encode_fixes(seeded_estimates(0)) == []


@pytest.mark.parametrize(
    "drop", ["x_m", "status", "t_ns", "cov_zz_m2", "vy_mps", "residual_rms_m"]
)
def test_a_table_without_an_estimates_column_is_a_one_line_error(drop: str) -> None:
    est = seeded_estimates(5, velocity=True).drop(columns=[drop])
    with pytest.raises(FixTableError, match=f"lack the estimates column\\(s\\) {drop}:"):
        encode_fixes(est)

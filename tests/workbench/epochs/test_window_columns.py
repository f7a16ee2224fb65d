"""A window's columns taken once (Columns) read as the DataFrame's."""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.epochs.tables import Columns, codes_of


def _table() -> pd.DataFrame:
    return pd.DataFrame({
        "t_ns": np.array([3, 1, 2], dtype=np.int64),
        "node": pd.Categorical(["A2", "S0", None], categories=["S0", "A2", "A9"]),
        "src": ["T1", "T0", "T1"],  # not categorical: categorised as codes_of does
        "rxp_dbm": np.array([-80, -81, -79], dtype=np.int64),
    })


def test_columns_read_the_values_and_codes_of_the_dataframe() -> None:
    df = _table()
    cols = Columns(df)
    assert len(cols) == 3 and "node" in cols and "fpp_dbm" not in cols
    np.testing.assert_array_equal(cols["t_ns"], df["t_ns"].to_numpy())
    assert cols["t_ns"] is cols["t_ns"]  # taken once
    assert cols.floats("rxp_dbm").dtype == np.float64
    np.testing.assert_array_equal(cols.floats("rxp_dbm"), df["rxp_dbm"].to_numpy(dtype=float))
    for name, names in (("node", ("A2", "S0")), ("src", ["T1"])):
        np.testing.assert_array_equal(cols.codes_of(name, names), codes_of(df[name], names))
    np.testing.assert_array_equal(cols.codes_of("node", ("A2", "S0")), [0, 1, -1])
    codes, categories = cols.categories("node")
    assert categories == ["S0", "A2", "A9"] and codes.tolist() == [1, 0, -1]
    assert Columns.of(cols) is cols

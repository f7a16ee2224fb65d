"""Column helpers for the reader's categorical tables: codes of named values, rows of a column.
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def codes_of(column: pd.Series, names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Return, per row, the index of the row's value in ``names`` (-1: not there / missing)."""
    cat = column if isinstance(column.dtype, pd.CategoricalDtype) else column.astype("category")
    lut = np.array([names.index(c) if c in names else -1 for c in cat.cat.categories] + [-1])
    return lut[cat.cat.codes.to_numpy()]


def column_rows(df: pd.DataFrame, name: str, rows: np.ndarray) -> np.ndarray:
    """Return column ``name`` at the ascending ``rows`` (the column itself, read-only, for all)."""
    values = df[name].to_numpy()
    return values if len(rows) == len(values) else values[rows]

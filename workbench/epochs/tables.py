"""Column helpers for the reader's categorical tables: codes of named values, rows of a column,
and :class:`Columns`, a table's columns taken once each.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd


def codes_of(column: pd.Series, names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Return, per row, the index of the row's value in ``names`` (-1: not there / missing)."""
    codes, categories = _categorical(column)
    return _lookup(codes, categories, names)


def column_rows(df: pd.DataFrame | Columns, name: str, rows: np.ndarray) -> np.ndarray:
    """Return column ``name`` at the ascending ``rows`` (the column itself, read-only, for all)."""
    values = df[name] if isinstance(df, Columns) else df[name].to_numpy()
    return values if len(rows) == len(values) else values[rows]


def _categorical(column: pd.Series) -> tuple[np.ndarray, list[str]]:
    """Return (codes (n,), category names) of a column (categorised first if it is not)."""
    cat = column if isinstance(column.dtype, pd.CategoricalDtype) else column.astype("category")
    values = cat.array  # the Categorical itself: its codes without a Series around them
    assert isinstance(values, pd.Categorical)
    return values.codes, [str(c) for c in values.categories.tolist()]


def _lookup(codes: np.ndarray, categories: list[str],
            names: list[str] | tuple[str, ...]) -> np.ndarray:
    lut = np.array([names.index(c) if c in names else -1 for c in categories] + [-1])
    return lut[codes]


class Columns:
    """The columns of one table (a window's rows), each taken from the DataFrame once.

    Taking a column from a DataFrame costs a fixed ~0.1-0.2 ms, and a categorical's codes
    and categories as much again: on a window of a few rows that overhead is the whole
    cost, so a stream step reads every column through this. ``table[name]`` is the column
    as a numpy array (read-only: shared with the DataFrame); :meth:`codes_of` and
    :meth:`categories` read a string column's categorical codes. :meth:`prepared` takes
    the columns as arrays already (a live feed's window) and builds the DataFrame
    (:attr:`table`) only if something asks for it.
    """

    def __init__(self, table: pd.DataFrame) -> None:
        self._table: pd.DataFrame | None = table
        self._make: Callable[[], pd.DataFrame] | None = None
        self.names = frozenset(table.columns)
        self._n = len(table)
        self._values: dict[str, np.ndarray] = {}
        self._cats: dict[str, tuple[np.ndarray, list[str]]] = {}

    @classmethod
    def prepared(cls, n: int, values: dict[str, np.ndarray],
                 cats: dict[str, tuple[np.ndarray, list[str]]],
                 make: Callable[[], pd.DataFrame]) -> Columns:
        """Return the columns of an ``n``-row table given as arrays: numbers in ``values``,
        strings as (codes, category names) in ``cats``; ``make`` builds the same table as
        a DataFrame, called only when :attr:`table` (or a string column's values) is read."""
        self = cls.__new__(cls)
        self._table, self._make = None, make
        self.names = frozenset(values) | frozenset(cats)
        self._n = n
        self._values, self._cats = dict(values), dict(cats)
        return self

    @property
    def table(self) -> pd.DataFrame:
        """Return the table as a DataFrame (built now if it was given as arrays)."""
        if self._table is None:
            assert self._make is not None
            self._table = self._make()
        return self._table

    @classmethod
    def of(cls, table: pd.DataFrame | Columns) -> Columns:
        """Return ``table``'s columns (itself when it already is one)."""
        return table if isinstance(table, Columns) else cls(table)

    def __len__(self) -> int:
        return self._n

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def __getitem__(self, name: str) -> np.ndarray:
        v = self._values.get(name)
        if v is None:
            v = self._values[name] = self.table[name].to_numpy()
        return v

    def floats(self, name: str) -> np.ndarray:
        """Return column ``name`` as float64."""
        v = self[name]
        return v if v.dtype == np.float64 else v.astype(float)

    def categories(self, name: str) -> tuple[np.ndarray, list[str]]:
        """Return (codes (n,), category names) of string column ``name``."""
        c = self._cats.get(name)
        if c is None:
            c = self._cats[name] = _categorical(self.table[name])
        return c

    def codes_of(self, name: str, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Return, per row, the index of column ``name``'s value in ``names`` (-1: not there)."""
        codes, categories = self.categories(name)
        return _lookup(codes, categories, names)

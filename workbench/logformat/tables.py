"""Typed tables: batches -> DataFrames (the reader's decoding of one table), and empty tables.

:class:`TableDecoder` decodes a table's batch messages group by group (the writer's compact
JSON with numpy, anything else with pyarrow); :class:`Rows` compacts rows re-parsed from raw
chunks; :func:`frame_of_groups` joins the groups into one DataFrame in time order
(:func:`columns_of_groups` into columns, which iter_windows cuts into windows first).
"""

from __future__ import annotations

import functools
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pajson

from workbench.gateway.ingest import (
    Columns,
    ColumnType,
)
from workbench.logformat._batchjson import CompactDecoder, Filled, Layout, Runs
from workbench.logformat._jsonitems import Codes as _Codes
from workbench.logformat.schema import (
    _B,
    _F,
    _I,
    _OPTIONAL,
    _PER_GATEWAY,
    _S,
    _Y,
    TABLES,
    _message_columns,
    object_column,
)
from workbench.model.errors import LogFormatError


@functools.cache
def table_specs(table: str, names: frozenset[str] | None = None
                ) -> tuple[tuple[str, ColumnType], ...]:
    """Return the table's columns (name, type) in order: all, or those in ``names`` and t_ns.

    LogFormatError for a name that is not one of the table's columns."""
    specs = TABLES[table]
    if names is None:
        return specs
    unknown = names - {name for name, _ in specs}
    if unknown:
        raise LogFormatError(f"table {table!r} has no column(s) {sorted(unknown)}; its columns "
                             f"are {', '.join(name for name, _ in specs)}")
    return tuple(s for s in specs if s[0] in names or s[0] == "t_ns")


def arrow_type(ctype: ColumnType) -> pa.DataType:
    return {_S: pa.string(), _I: pa.int64(), _F: pa.float64(), _B: pa.bool_(),
            _Y: pa.string()}[ctype]


def arrow_schema(table: str) -> pa.Schema:
    fields = [pa.field("gateway", pa.string())] if table in _PER_GATEWAY else []
    fields += [pa.field(n, pa.list_(arrow_type(c))) for n, c in _message_columns(table)]
    return pa.schema(fields)


class TableDecoder:
    """Collects the batch messages of one table and decodes them group by group into columns.

    With a pool, each full group is decoded on a worker while reading goes on; its
    future joins ``submitted``, the pass's list of groups in the order they filled up.
    With ``names``, only those columns (and t_ns) are decoded: the others are not parsed.
    """

    _GROUP_BYTES = 16 << 20

    def __init__(self, table: str, path: Path, pool: ThreadPoolExecutor | None = None,
                 submitted: list[Future[Any]] | None = None, *,
                 names: frozenset[str] | None = None) -> None:
        self.table = table
        self._path = path
        self._schema = arrow_schema(table)
        self._specs = table_specs(table, names)
        arrays = {name for name, _ in _message_columns(table)}
        layout = Layout(_message_columns(table), table in _PER_GATEWAY,
                        frozenset(_OPTIONAL & arrays))
        skip = frozenset(name for name, _ in TABLES[table]) - {n for n, _ in self._specs}
        self.compact = CompactDecoder(layout, skip) if layout.supported else None
        self._pool = pool
        self._submitted = [] if submitted is None else submitted
        self._payloads: list[bytes] = []
        self._bytes = 0
        self._groups: list[Future[dict[str, Any]]] = []

    def add(self, payload: bytes) -> None:
        """Queue one message's JSON payload."""
        self._payloads.append(payload)
        self._bytes += len(payload)
        if self._bytes >= self._GROUP_BYTES:
            self.close_group()

    def close_group(self, parts: int = 1) -> None:
        """Start decoding the messages queued since the last group (at once, without a pool),
        as up to ``parts`` groups that workers can decode side by side."""
        if not self._payloads:
            return
        payloads, self._payloads, self._bytes = self._payloads, [], 0
        step = -(-len(payloads) // max(1, parts))
        for start in range(0, len(payloads), step):
            group = payloads[start:start + step]
            if self._pool is None:
                done: Future[dict[str, Any]] = Future()
                done.set_result(self.decode(group))  # raises here, as the caller expects
            else:
                done = self._pool.submit(self.decode, group)
                self._submitted.append(done)
            self._groups.append(done)

    def decode(self, payloads: list[bytes]) -> dict[str, Any]:
        """Return the columns of one group: the compact decoder's, else the general path's."""
        group = None if self.compact is None else self.compact.decode(payloads)
        return self._parse_json(payloads) if group is None else group

    def _parse_json(self, payloads: list[bytes]) -> dict[str, Any]:
        """Return the columns of a group parsed as general JSON (any layout, any writer)."""
        # Line breaks are JSON whitespace outside strings; newline-delimited parsing needs none.
        payloads[:] = [p.replace(b"\n", b" ").replace(b"\r", b" ")
                       if b"\n" in p or b"\r" in p else p for p in payloads]
        # A block must hold the longest message: pyarrow never splits a row across blocks.
        block = max(1 << 22, 2 * max(len(p) for p in payloads))
        buf = b"\n".join(payloads)
        payloads.clear()  # the caller's list too: the messages now live in buf only
        opts = pajson.ParseOptions(explicit_schema=self._schema, unexpected_field_behavior="ignore")
        try:
            tab = pajson.read_json(pa.BufferReader(buf), parse_options=opts,
                                   read_options=pajson.ReadOptions(block_size=block))
        except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
            raise LogFormatError(f"{self._path}: a {self.table} batch is malformed: {err}") from err
        del buf
        group = self._columns(tab)
        del tab
        pa.default_memory_pool().release_unused()  # the group now lives in numpy memory
        return group

    def _columns(self, tab: pa.Table) -> dict[str, Any]:
        t_col = tab.column("t_ns")
        if t_col.null_count:
            raise LogFormatError(f"{self._path}: a {self.table} batch has no t_ns array")
        lengths = pc.list_value_length(t_col).to_numpy().astype(np.int64)
        cols: dict[str, Any] = {}
        for name, ctype in self._specs:
            if name == "gateway" and self.table in _PER_GATEWAY:
                enc = tab.column(name).combine_chunks().dictionary_encode()
                codes = np.repeat(enc.indices.to_numpy(zero_copy_only=False).astype(np.int32),
                                  lengths)
                cols[name] = _Codes(codes, enc.dictionary.to_pylist())
            else:
                cols[name] = self._flatten(name, ctype, tab.column(name), lengths)
        return cols

    def _flatten(self, name: str, ctype: ColumnType, col: pa.ChunkedArray,
                 lengths: np.ndarray) -> Any:
        col_lengths = pc.fill_null(pc.list_value_length(col), -1).to_numpy()
        valid = col_lengths >= 0
        if not valid.all() and name not in _OPTIONAL:
            raise LogFormatError(f"{self._path}: a {self.table} batch lacks its {name} array")
        if np.any(col_lengths[valid] != lengths[valid]):
            raise LogFormatError(
                f"{self._path}: a {self.table} batch has a {name} array of another length"
            )
        values = arrow_to_numpy(pc.list_flatten(col).combine_chunks(), ctype)
        if valid.all():
            return values
        out = np.full(int(lengths.sum()), -1, dtype=np.int64)
        out[np.repeat(valid, lengths)] = values
        return out

    def frame(self) -> pd.DataFrame:
        """Return the decoded table, sorted by t_ns (stable)."""
        self.close_group()
        groups, self._groups = self._groups, []
        return frame_of_groups(self.table, [g.result() for g in groups], self._pool)


def frame_of_groups(table: str, groups: list[dict[str, Any]],
                     pool: ThreadPoolExecutor | None = None) -> pd.DataFrame:
    """Return the table made of column groups (numpy arrays, or _Codes for strings), sorted
    stably by t_ns; with a pool, its columns are merged and sorted in parallel."""
    if not groups:
        return empty_table(table)
    return table_frame(table, columns_of_groups(table, groups, pool))


def columns_of_groups(table: str, groups: list[dict[str, Any]],
                      pool: ThreadPoolExecutor | None = None, *,
                      names: frozenset[str] | None = None) -> dict[str, Any]:
    """Return the columns of ``groups`` joined and sorted stably by t_ns: numpy arrays, and
    _Codes for strings (all, or ``names`` and t_ns). The groups are emptied on the way."""
    t = np.concatenate([g.pop("t_ns") for g in groups])
    order = np.argsort(t, kind="stable") if len(t) > 1 and np.any(t[1:] < t[:-1]) else None

    def column(spec: tuple[str, ColumnType]) -> Any:
        name, ctype = spec
        if name == "t_ns":
            return t if order is None else t[order]
        # Each group's column is freed once merged, so the groups shrink as columns are made.
        return sorted_values([g.pop(name) for g in groups], ctype, order)

    specs = table_specs(table, names)
    cols = list(map(column, specs) if pool is None else pool.map(column, specs))
    return dict(zip([name for name, _ in specs], cols))


def table_frame(table: str, cols: dict[str, Any]) -> pd.DataFrame:
    """Return the DataFrame of a table's columns (strings as _Codes become categoricals):
    those of ``cols``, in the table's order."""
    names = None if len(cols) == len(TABLES[table]) else frozenset(cols)
    specs = table_specs(table, names)
    # Integer keys, then the table's own column index: pandas builds a string index of the
    # keys otherwise, which costs more than the rest of a small window's frame.
    frame = pd.DataFrame({i: categorical(cols[name]) if ctype is ColumnType.STR else cols[name]
                          for i, (name, ctype) in enumerate(specs)}, copy=False)
    frame.columns = _column_index(table, names)
    return frame


@functools.cache
def _column_index(table: str, names: frozenset[str] | None) -> pd.Index:
    return pd.Index([name for name, _ in table_specs(table, names)])


def categorical(col: _Codes) -> pd.Categorical:
    """Return a string column as a pandas categorical over its categories."""
    # The codes are this module's own; checking them, and building the dtype anew (which
    # hashes its categories), cost milliseconds per column of a small window.
    return pd.Categorical.from_codes(col.codes, dtype=_dtype(tuple(col.categories)),
                                     validate=False)


@functools.lru_cache(maxsize=256)
def _dtype(categories: tuple[str, ...]) -> pd.CategoricalDtype:
    return pd.CategoricalDtype(pd.Index(categories, dtype="str"))


def used_codes(col: _Codes) -> _Codes:
    """Return the string column with only the categories its rows use (their order kept)."""
    counts = np.bincount(col.codes, minlength=len(col.categories))
    used = np.flatnonzero(counts)
    if len(used) == len(col.categories):
        return col
    lut = np.full(len(col.categories), -1, dtype=np.int32)
    lut[used] = np.arange(len(used), dtype=np.int32)
    return _Codes(lut[col.codes], [col.categories[i] for i in used.tolist()])


def sorted_column(parts: list[Any], ctype: ColumnType, order: np.ndarray | None) -> Any:
    """Return one column of the frame: its group parts joined and put in ``order``."""
    values = sorted_values(parts, ctype, order)
    return categorical(values) if ctype is ColumnType.STR else values


def sorted_values(parts: list[Any], ctype: ColumnType, order: np.ndarray | None) -> Any:
    """Return one column's group parts joined and put in ``order`` (strings as _Codes)."""
    fills = {p.value for p in parts if isinstance(p, Filled)}
    if len(fills) == 1 and all(isinstance(p, Filled) for p in parts):
        return np.full(sum(p.rows for p in parts), fills.pop(), dtype=np.int64)
    if fills:
        parts = [np.full(p.rows, p.value, dtype=np.int64) if isinstance(p, Filled) else p
                 for p in parts]
    if ctype is ColumnType.STR:
        merged = merge_codes(parts)
        del parts[:]  # the caller's list too: each part is freed before the sorted copy
        return merged if order is None else _Codes(merged.codes[order], merged.categories)
    # A lone part that owns its memory (a decoded group's) is handed over, not copied.
    col = parts[0] if len(parts) == 1 and parts[0].base is None else np.concatenate(parts)
    del parts[:]
    return col if order is None else col[order]


def arrow_to_numpy(arr: pa.Array, ctype: ColumnType) -> Any:
    """Return one flattened Arrow column as numpy (strings as codes into categories)."""
    # np.array(...) copies out of Arrow's pool, which can then return the parse buffers.
    if ctype is ColumnType.STR:
        enc = arr.dictionary_encode()
        return _Codes(np.array(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int32),
                      enc.dictionary.to_pylist())
    if ctype is ColumnType.BYTES:
        return object_column([s.encode("latin-1") for s in arr.to_pylist()])
    if ctype is ColumnType.INT:
        arr = pc.fill_null(arr, -1)
    dtype = {_I: np.int64, _F: np.float64, _B: bool}[ctype]
    return np.array(arr.to_numpy(zero_copy_only=False), dtype=dtype)


def merge_codes(parts: list[_Codes | Runs]) -> _Codes:
    """Return one code column over the sorted union of the parts' categories."""
    union = sorted(set().union(*(p.categories for p in parts)))
    if all(isinstance(p, _Codes) and p.categories == union for p in parts):
        return _Codes(np.concatenate([p.codes for p in parts]), union)  # nothing to remap
    index = {c: i for i, c in enumerate(union)}
    remapped = []
    for p in parts:
        lut = np.array([index[c] for c in p.categories], dtype=np.int32)
        remapped.append(lut[p.codes] if len(p.codes) else p.codes.astype(np.int32))
    runs = [p for p in parts if isinstance(p, Runs)]
    if len(runs) == len(parts):  # one string per message: expanded once
        return _Codes(np.repeat(np.concatenate(remapped), np.concatenate([p.rows for p in runs])),
                      union)
    expanded = [np.repeat(codes, p.rows) if isinstance(p, Runs) else codes
                for codes, p in zip(remapped, parts)]
    return _Codes(np.concatenate(expanded), union)



def empty_table(table: str, names: frozenset[str] | None = None) -> pd.DataFrame:
    """Return a table with no rows and the columns and dtypes of a decoded one (all, or
    ``names`` and t_ns)."""
    cols = {name: sorted_column([_Codes(np.empty(0, dtype=np.int32), [])], c, None)
            if c is ColumnType.STR else
            np.empty(0, dtype={_I: np.int64, _F: np.float64, _B: bool, _Y: object}[c])
            for name, c in table_specs(table, names)}
    return pd.DataFrame(cols, copy=False)


def compact(table: str, parts: list[Columns]) -> dict[str, Any]:
    """Return in-memory column parts (the reparse path) as one group of compact columns."""
    group: dict[str, Any] = {}
    for name, ctype in TABLES[table]:
        values = np.concatenate([p[name] for p in parts])
        if ctype is ColumnType.STR:
            cats, codes = np.unique(values.astype(str), return_inverse=True)
            group[name] = _Codes(codes.astype(np.int32), cats.tolist())
        elif ctype is ColumnType.BYTES:
            group[name] = object_column(list(values))
        else:
            group[name] = values.astype({_I: np.int64, _F: np.float64, _B: bool}[ctype])
    return group


class Rows:
    """Rows of one table arriving in small parts, compacted into groups as they pile up."""

    _GROUP_ROWS = 1 << 16

    def __init__(self, table: str) -> None:
        self.table = table
        self._parts: list[Columns] = []
        self._rows = 0
        self._groups: list[dict[str, Any]] = []

    def add(self, cols: Columns) -> None:
        """Append one part (the table's columns, equal lengths)."""
        self._parts.append(cols)
        self._rows += len(cols["t_ns"])
        if self._rows >= self._GROUP_ROWS:
            self._close_group()

    def _close_group(self) -> None:
        if self._parts:
            self._groups.append(compact(self.table, self._parts))
        self._parts, self._rows = [], 0

    def frame(self) -> pd.DataFrame:
        """Return the table of every row added."""
        self._close_group()
        groups, self._groups = self._groups, []
        return frame_of_groups(self.table, groups)

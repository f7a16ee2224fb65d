"""Compact batch decoder: what it takes reads exactly as the general JSON path reads it,
and what it does not take (other writers' JSON) falls back to that path.

Every comparison here is exact (check_exact, signs of zeros, NaN positions): both paths
parse the same decimal text with correctly rounded parsers, so no tolerance is owed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from mcap.writer import Writer

from tests.support.events import random_events
from workbench.gateway.codec import format_line
from workbench.gateway.ingest import ColumnType
from workbench.logformat import _batchjson as batchjson
from workbench.logformat._batchjson import CompactDecoder, Layout
from workbench.logformat._jsonitems import PAD, fixed_width
from workbench.logformat.reader import read_log
from workbench.logformat.schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    TABLES,
    _message_columns,
    json_schema,
)
from workbench.logformat.tables import TableDecoder, columns_of_groups, table_frame
from workbench.logformat.writer import LogWriter
from workbench.model.errors import LogFormatError

T0_NS = 1_700_000_000_000_000_000
MS = 1_000_000


_TABLE_OF_LAYOUT = {_message_columns(t): t for t in TABLES}


class Spy:
    """Counts the groups the compact decoder took and those it left to the general path."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, force_general: bool = False) -> None:
        self.taken: list[str] = []
        self.declined: list[str] = []
        real = CompactDecoder.decode

        def decode(decoder: CompactDecoder, payloads: list[bytes]) -> Any:
            table = _TABLE_OF_LAYOUT[decoder._layout.columns]
            out = None if force_general else real(decoder, payloads)
            (self.declined if out is None else self.taken).append(table)
            return out

        monkeypatch.setattr(CompactDecoder, "decode", decode)


def read_both(path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Any, Any, Spy]:
    """Return the log read as usual and read by the general JSON path only, and the spy."""
    with monkeypatch.context() as m:
        spy = Spy(m)
        fast = read_log(path)
    with monkeypatch.context() as m:
        Spy(m, force_general=True)
        general = read_log(path)
    return fast, general, spy


def assert_same_tables(a: Any, b: Any) -> None:
    for table in TABLES:
        x, y = a.table(table), b.table(table)
        pd.testing.assert_frame_equal(x, y, check_exact=True)
        for name in x.columns:
            if x[name].dtype.kind == "f":  # -0.0 == 0.0 for pandas; the sign must survive too
                np.testing.assert_array_equal(np.signbit(x[name].to_numpy()),
                                              np.signbit(y[name].to_numpy()))


def test_the_writers_own_batches_take_the_compact_path_and_read_as_json_does(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    path = tmp_path / "own.mcap"
    with LogWriter(path, source="test") as w:
        for g in ("gw1", "gw2"):
            w.add_gateway(g, f"socket://h:{g}")
        streams = {g: [format_line(e) for e in random_events(rng, node, 3000)]
                   for g, node in (("gw1", "A1"), ("gw2", "A2"))}
        for i in range(0, 3000, 25):
            for k, (g, lines) in enumerate(streams.items()):
                w.write_raw(g, T0_NS + i * MS + k, b"".join(lines[i:i + 25]))
        n = 4000
        t = T0_NS + np.sort(rng.integers(0, 10**10, n))
        xyz = rng.normal(0, 3, (3, n)) * 10.0 ** rng.integers(-8, 8, (3, n))
        xyz[0, ::97] = np.nan
        xyz[1, ::89] = -0.0
        w.write_truth(t, rng.choice(["T1", "T2", "T10"], n), *xyz)
        w.write_ranges(pd.DataFrame({"t_ns": t, "tag": "T1", "anchor": rng.choice(["A1", "A2"], n),
                                     "range_m": rng.uniform(0, 9, n), "var_m2": 1e-5}))
    fast, general, spy = read_both(path, monkeypatch)
    assert not spy.declined and len(spy.taken) >= 5
    assert_same_tables(fast, general)
    assert np.isnan(fast.truth["x_m"]).sum() == len(range(0, n, 97))


def _third_party_log(path: Path, table: str, bodies: list[bytes]) -> Path:
    """Write a log as another program might: mcap's own writer, the format record, and the
    table's channel with its JSON Schema carrying the given message texts."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(FORMAT_NAME, {"format_version": FORMAT_VERSION, "source": "other"})
        schema = json.dumps(json_schema(table)).encode()
        cid = w.register_channel(table, "json",
                                 w.register_schema(f"uwb_workbench.{table}", "jsonschema", schema))
        for i, body in enumerate(bodies):
            w.add_message(cid, T0_NS + i, body, T0_NS + i)
        w.finish()
    return path


def _rx_body(rng: np.random.Generator, n: int, gateway: str = "gw1") -> dict[str, Any]:
    ts = rng.integers(0, 2**40, n).tolist()
    return {"gateway": gateway, "t_ns": (T0_NS + np.sort(rng.integers(0, 10**9, n))).tolist(),
            "node": ["A1"] * n, "lseq": list(range(n)), "frame": ["SYNC", "RANGE"] * (n // 2),
            "src": rng.choice(["S0", "T1", "T10"], n).tolist(), "seq": [i % 256 for i in range(n)],
            "ts": ts, "rxp_dbm": np.round(rng.uniform(-95, -60, n), 1).tolist(),
            "fpp_dbm": np.round(rng.uniform(-95, -60, n), 1).tolist(),
            "cfo_ppm": np.round(rng.normal(0, 8, n), 3).tolist(),
            "sync_tx_ts": [t if i % 2 == 0 else -1 for i, t in enumerate(ts)]}


def _compact(body: dict[str, Any]) -> bytes:
    return json.dumps(body, separators=(",", ":")).encode()


def _variants() -> dict[str, tuple[list[bytes], bool]]:
    """Return message texts of rx batches by case, and whether the compact path takes them."""
    rng = np.random.default_rng(11)
    bodies = [_rx_body(rng, 40, g) for g in ("gw1", "gw2", "gw1")]
    nulls = [dict(b, rxp_dbm=[None if i % 3 else v for i, v in enumerate(b["rxp_dbm"])],
                  cfo_ppm=[None] * 40) for b in bodies]
    odd_floats = [dict(b, fpp_dbm=[-0.0, 1e-05, 1.5e+20, 0.30000000000000004, -1e-300] * 8)
                  for b in bodies]
    no_optional = [{k: v for k, v in b.items() if k != "sync_tx_ts"} for b in bodies]
    unicode = [dict(b, src=["T\u00e9", "S,0", "", "T1"] * 10) for b in bodies]
    long_strings = [dict(b, src=["a-rather-long-tag-id", "T1"] * 20) for b in bodies]
    empty = {k: ("gw3" if k == "gateway" else []) for k in bodies[0]}
    return {
        "compact": ([_compact(b) for b in bodies], True),
        "an empty batch among them": ([_compact(b) for b in (bodies[0], empty, *bodies[1:])],
                                      True),
        "only empty batches": ([_compact(empty)] * 3, True),
        "nulls in float arrays": ([_compact(b) for b in nulls], True),
        "exponents, 17 digits, negative zero": ([_compact(b) for b in odd_floats], True),
        "missing optional arrays": ([_compact(b) for b in no_optional], True),
        "raw UTF-8 and commas in strings": (
            [json.dumps(b, separators=(",", ":"), ensure_ascii=False).encode()
             for b in unicode], True),
        "long strings": ([_compact(b) for b in long_strings], True),
        "whitespace": ([json.dumps(b).encode() for b in bodies], False),
        "indented": ([json.dumps(b, indent=2).encode() for b in bodies], False),
        "other key order": ([_compact(dict(reversed(list(b.items())))) for b in bodies], False),
        "escaped strings": ([json.dumps(b, separators=(",", ":")).encode() for b in unicode],
                            False),
        "unknown key": ([_compact(dict(b, extra=[1, 2])) for b in bodies], False),
        "null in an integer array": ([_compact(dict(b, seq=[None] + b["seq"][1:]))
                                      for b in bodies], False),
    }


@pytest.mark.parametrize("case", list(_variants()))
def test_other_writers_json_reads_as_the_general_path_reads_it(
        case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bodies, compact = _variants()[case]
    path = _third_party_log(tmp_path / "other.mcap", "rx", bodies)
    fast, general, spy = read_both(path, monkeypatch)
    assert (set(spy.taken), set(spy.declined)) == (({"rx"}, set()) if compact else (set(), {"rx"}))
    assert_same_tables(fast, general)
    assert len(fast.rx) == (0 if case == "only empty batches" else 120)


@pytest.mark.parametrize("case", list(_variants()))
def test_a_column_selection_decodes_those_columns_as_a_whole_decode_does(
        case: str, tmp_path: Path) -> None:
    bodies, compact = _variants()[case]
    names = frozenset({"gateway", "src", "ts", "cfo_ppm", "sync_tx_ts"})
    whole = TableDecoder("rx", tmp_path / "x.mcap").decode(list(bodies))
    some = TableDecoder("rx", tmp_path / "x.mcap", names=names).decode(list(bodies))
    assert set(some) == names | {"t_ns"}
    a = table_frame("rx", columns_of_groups("rx", [whole]))
    b = table_frame("rx", columns_of_groups("rx", [some], names=names))
    assert list(b.columns) == [c for c, _ in TABLES["rx"] if c in names | {"t_ns"}]
    pd.testing.assert_frame_equal(b, a[list(b.columns)], check_exact=True)


def _errors_of(path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[str, str]:
    messages = []
    for force in (False, True):
        with monkeypatch.context() as m:
            Spy(m, force_general=force)
            with pytest.raises(LogFormatError) as err:
                read_log(path)
            messages.append(str(err.value))
    return messages[0], messages[1]


@pytest.mark.parametrize("text", [
    b'{"gateway":"gw1","t_ns":[1,2],"node":["A","A"],"lseq":[01,2]',  # leading zero
    b'{"gateway":"gw1","t_ns":[1,2],"node":["A","A"],"lseq":[1,99999999999999999999]',
    b'{"gateway":"gw1","t_ns":[1,2],"node":["A","A"],"lseq":[1]',  # another length
    b'{"gateway":"gw1","t_ns":[1,2],"node":["A","A"],"lseq":[1,-]',
])
def test_invalid_batches_fail_as_the_general_path_says(
        text: bytes, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rest = (b',"frame":["SYNC","SYNC"],"src":["S0","S0"],"seq":[1,2],"ts":[5,6],'
            b'"rxp_dbm":[-80.0,-81.5],"fpp_dbm":[-82.0,-83.0],"cfo_ppm":[0.5,1.25]}')
    path = _third_party_log(tmp_path / "bad.mcap", "rx", [text + rest])
    fast, general = _errors_of(path, monkeypatch)
    assert fast == general and "rx batch" in fast


@pytest.mark.parametrize("node", [
    b'["A1""A1",,"A1"]',  # as many copies and commas, in the wrong places
    b'["A1","A1"]',  # one item short
])
def test_repeated_strings_are_checked_item_by_item(
        node: bytes, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    text = (b'{"gateway":"gw1","t_ns":[1,2,3],"node":' + node + b',"lseq":[1,2,3],'
            b'"frame":["SYNC","SYNC","SYNC"],"src":["S0","S0","S0"],"seq":[1,2,3],'
            b'"ts":[5,6,7],"rxp_dbm":[-80.0,-81.5,-82.0],"fpp_dbm":[-82.0,-83.0,-84.0],'
            b'"cfo_ppm":[0.5,1.25,2.0]}')
    path = _third_party_log(tmp_path / "bad.mcap", "rx", [text])
    fast, general = _errors_of(path, monkeypatch)
    assert fast == general and "rx batch" in fast


def test_lengths_must_agree_message_by_message(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Two messages whose lseq arrays trade one item keep the group's totals right."""
    rng = np.random.default_rng(3)
    a, b = _rx_body(rng, 10), _rx_body(rng, 10)
    a["lseq"], b["lseq"] = a["lseq"] + [10], b["lseq"][:-1]
    wide = 10**12 + np.arange(11)  # ts of one width: parsed eight digits at a time
    c, d = dict(a, lseq=list(range(10)), ts=wide.tolist()), dict(b, lseq=list(range(10)),
                                                                 ts=wide[:9].tolist())
    for name, pair in (("lseq", (a, b)), ("wide ts", (c, d))):
        path = _third_party_log(tmp_path / "swap.mcap", "rx", [_compact(x) for x in pair])
        fast, general = _errors_of(path, monkeypatch)
        assert fast == general and "another length" in fast, name


def _decoder(table: str) -> CompactDecoder:
    names = {n for n, _ in TABLES[table]}
    cols = tuple(c for c in TABLES[table] if c[0] != "gateway")
    return CompactDecoder(Layout(cols, "gateway" in names and table != "status",
                                 frozenset({"sync_tx_ts", "poll_tx_ts", "resp_rx_ts",
                                            "final_tx_ts"} & names)))


def test_wide_integers_parse_eight_digits_at_a_time_exactly() -> None:
    rng = np.random.default_rng(5)
    dec = _decoder("truth")
    for width in (10, 13, 16, 19):
        t = rng.integers(10 ** (width - 1), min(10**width, 2**63), 70_000).astype(np.int64)
        body = {"t_ns": t.tolist(), "tag": ["T1"] * len(t), "x_m": [0.5] * len(t),
                "y_m": [1.0] * len(t), "z_m": [2.0] * len(t)}
        out = dec.decode([_compact(body)])
        assert out is not None
        np.testing.assert_array_equal(out["t_ns"], t)
    assert fixed_width(b"12,34,5a," + PAD, 2, 3) is None  # not a digit
    assert fixed_width(b"12,04,56," + PAD, 2, 3) is None  # a leading zero
    assert fixed_width(b"9" * 19 + b"," + PAD, 19, 1) is None  # beyond int64
    np.testing.assert_array_equal(fixed_width(b"12,34,56," + PAD, 2, 3), [12, 34, 56])


def test_numbers_parse_to_the_nearest_double_like_python() -> None:
    """Short and long decimals, exponents: both parse paths round as float() does."""
    rng = np.random.default_rng(9)
    mags = 10.0 ** rng.integers(-30, 30, 30_000)
    values = np.concatenate([np.round(rng.normal(0, 50, 30_000), 3),  # short items
                             rng.normal(0, 1, 30_000) * mags])  # 17 significant digits
    texts = [repr(float(v)) for v in values] + ["1E5", "-0.0", "2.5e-3", "0.1e+2"]
    n = len(texts)
    body = (b'{"t_ns":[' + b",".join([b"1"] * n) + b'],"tag":[' + b",".join([b'"T"'] * n)
            + b'],"x_m":[' + ",".join(texts).encode() + b'],"y_m":['
            + ",".join(texts[:30_000] * 2 + texts[60_000:]).encode() + b'],"z_m":['
            + b",".join([b"null"] * n) + b"]}")
    out = _decoder("truth").decode([body])
    assert out is not None
    want = np.array([float(s) for s in texts])
    np.testing.assert_array_equal(out["x_m"], want)
    np.testing.assert_array_equal(np.signbit(out["x_m"]), np.signbit(want))
    assert np.isnan(out["z_m"]).all()


def _tdoa_text(tags: list[str], ascii_only: bool = False) -> bytes:
    n = len(tags)
    body = {"t_ns": [1] * n, "tag": tags, "anchor_a": ["A1"] * n, "anchor_b": tags[::-1],
            "ddiff_m": [0.0] * n, "var_m2": [None] * n}
    return json.dumps(body, separators=(",", ":"), ensure_ascii=ascii_only).encode()


@pytest.mark.parametrize("tags", [
    ["T1", "", "S,0", "\u00e9t\u00e9", "1234567", "x y"] * 2,  # short: told apart by bytes
    ["12345678", "a longer tag id", "T1", ""] * 3,  # long: split at their commas
])
def test_strings_keep_their_exact_text(tags: list[str]) -> None:
    out = _decoder("tdoa").decode([_tdoa_text(tags)])
    assert out is not None
    for name, want in (("tag", tags), ("anchor_b", tags[::-1]), ("anchor_a", ["A1"] * len(tags))):
        col = out[name]
        codes = np.repeat(col.codes, col.rows) if isinstance(col, batchjson.Runs) else col.codes
        assert [col.categories[c] for c in codes] == want


@pytest.mark.parametrize("tags", [
    ["a long tag, with a comma", "T1"],  # long with a comma: not split by the fast path
    ["\u00e9t\u00e9", "T1"],  # escaped (ensure_ascii)
])
def test_strings_it_cannot_split_go_to_the_general_path(tags: list[str]) -> None:
    assert _decoder("tdoa").decode([_tdoa_text(tags, ascii_only=True)]) is None


def test_layouts_it_cannot_parse_are_refused_up_front() -> None:
    with pytest.raises(LogFormatError, match="str, int and float"):
        CompactDecoder(Layout((("t_ns", ColumnType.INT), ("line", ColumnType.BYTES)), True,
                              frozenset()))
    with pytest.raises(LogFormatError, match="first array is t_ns"):
        CompactDecoder(Layout((("tag", ColumnType.STR), ("t_ns", ColumnType.INT)), False,
                              frozenset()))

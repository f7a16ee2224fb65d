"""iter_windows: windows of host time that concatenate to read_log's tables, read lazily."""

from __future__ import annotations

import dataclasses
import threading
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.writer import CompressionType, Writer

from tests.support.logfiles import damaged_copy
from tests.support.paths import SAMPLES
from workbench.logformat import _batchjson, stream
from workbench.logformat.reader import _Stream, read_log
from workbench.logformat.recover import _copy_records, recover
from workbench.logformat.schema import TABLES
from workbench.logformat.stream import Window, iter_windows
from workbench.model.errors import LogFormatError

SAMPLE_LOGS = sorted(SAMPLES.glob("*.mcap"))
DRONE = SAMPLES / "drone-flight.mcap"
S = 1_000_000_000


def _windows(path: Path, window_ns: int, **kw: object) -> list[Window]:
    return list(iter_windows(path, window_ns, **kw))  # type: ignore[arg-type]


def _assert_windows_make(windows: list[Window], want: dict[str, pd.DataFrame]) -> None:
    """Assert that the windows tile time, hold their own rows, and join to ``want``."""
    for a, b in zip(windows, windows[1:]):
        assert a.end_ns == b.start_ns and a.end_ns - a.start_ns == b.end_ns - b.start_ns
    for table, ref in want.items():
        parts = [w.table(table) for w in windows]
        for w, part in zip(windows, parts):
            assert list(part.columns) == list(ref.columns)
            t = part["t_ns"].to_numpy()
            assert np.all((t >= w.start_ns) & (t < w.end_ns))
            for name in ref.columns:
                if isinstance(ref[name].dtype, pd.CategoricalDtype):
                    cats = list(part[name].cat.categories)
                    # Each window's categories: the sorted values it holds, no others.
                    assert cats == sorted(set(part[name].astype(str)))
                    assert part[name].cat.categories.dtype == ref[name].cat.categories.dtype
                else:
                    assert part[name].dtype == ref[name].dtype, (table, name)
        joined = pd.concat(parts, ignore_index=True)
        assert len(joined) == len(ref), table
        for name in ref.columns:
            if isinstance(ref[name].dtype, pd.CategoricalDtype):
                union = sorted(set().union(*(p[name].cat.categories for p in parts)))
                assert list(ref[name].cat.categories) == union, (table, name)
                assert np.array_equal(joined[name].astype(str).to_numpy(),
                                      ref[name].astype(str).to_numpy()), (table, name)
            else:
                pd.testing.assert_series_equal(joined[name], ref[name], check_exact=True,
                                               obj=f"{table}.{name}")


def _tables(path: Path) -> dict[str, pd.DataFrame]:
    lg = read_log(path)
    return {t: lg.table(t) for t in TABLES}


@pytest.mark.parametrize("sample", SAMPLE_LOGS, ids=lambda p: p.stem)
def test_windows_of_every_sample_join_to_read_logs_tables(sample: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete file goes through its index, silently
        windows = _windows(sample, S)
    assert len(windows) > 10
    _assert_windows_make(windows, _tables(sample))


def _rechunked(src: Path, dst: Path, chunk_size: int) -> Path:
    """Return ``dst``: every record of ``src`` rewritten into chunks of ``chunk_size``."""
    with open(dst, "wb") as out:
        _copy_records(_Stream(src).records(),
                      Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD))
    return dst


def test_rows_of_a_window_gathered_from_many_overlapping_chunks(tmp_path: Path) -> None:
    small = _rechunked(DRONE, tmp_path / "small.mcap", 4096)
    with open(small, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    starts = np.array(sorted(c.message_start_time for c in chunks))
    # Batches span up to a second of rows; these chunks start every few tens of ms.
    assert len(chunks) > 200 and np.median(np.diff(starts)) < 0.1 * S
    lg = read_log(small)
    span = lg.rx.groupby("gateway", observed=True)["t_ns"].agg(lambda t: t.max() - t.min())
    assert span.min() > 10 * S
    for window_ns in (S, 137_000_000):  # windows shorter than a batch, not a divisor of it
        _assert_windows_make(_windows(small, window_ns), {t: lg.table(t) for t in TABLES})


def test_only_the_requested_tables_are_decoded(tmp_path: Path) -> None:
    windows = _windows(DRONE, 5 * S, tables={"rx", "truth"})
    assert all(set(w.tables) == {"rx", "truth"} for w in windows)
    lg = read_log(DRONE, tables={"rx", "truth"})
    _assert_windows_make(windows, {"rx": lg.rx, "truth": lg.truth})
    with pytest.raises(LogFormatError, match="table 'tx' was not requested"):
        windows[0].table("tx")


def test_only_the_requested_columns_are_parsed_and_they_are_read_logs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    lg = read_log(DRONE, tables={"rx", "tx", "truth"})
    parsed: dict[int, int] = {}  # per decoding thread
    groups: list[tuple[str, int, set[str]]] = []
    column, decode = _batchjson._column, _batchjson.CompactDecoder.decode

    def counted(*args: object) -> object:
        parsed[threading.get_ident()] += 1
        return column(*args)  # type: ignore[arg-type]

    def noted(self: _batchjson.CompactDecoder, payloads: list[bytes]) -> object:
        parsed[threading.get_ident()] = 0
        cols = decode(self, payloads)
        assert cols is not None  # the samples are in the writer's compact layout
        arrays = {name for name, _ in self._layout.columns}
        table = next(t for t in ("rx", "tx", "truth") if arrays <= {n for n, _ in TABLES[t]})
        groups.append((table, parsed[threading.get_ident()], set(cols)))
        return cols

    monkeypatch.setattr(_batchjson, "_column", counted)
    monkeypatch.setattr(_batchjson.CompactDecoder, "decode", noted)
    columns = {"rx": ("ts", "src", "rxp_dbm"), "tx": ()}
    windows = _windows(DRONE, 5 * S, tables={"rx", "tx", "truth"}, columns=columns)
    monkeypatch.undo()
    _assert_windows_make(windows, {"rx": lg.rx[["t_ns", "src", "ts", "rxp_dbm"]],
                                   "tx": lg.tx[["t_ns"]], "truth": lg.truth})
    want = {"rx": {"t_ns", "src", "ts", "rxp_dbm"}, "tx": {"t_ns"},
            "truth": {name for name, _ in TABLES["truth"]}}
    for table, n_parsed, names in groups:
        assert names == want[table]
        assert n_parsed == len(names)  # the columns left out were never parsed
    assert {table for table, _, _ in groups} == set(want)
    assert list(_windows(DRONE, 5 * S, tables={"rx"})[0].table("rx").columns) == \
        list(lg.rx.columns)


def test_a_column_selection_is_checked_at_the_call() -> None:
    with pytest.raises(LogFormatError, match=r"table 'rx' has no column\(s\) \['nope'\]"):
        iter_windows(DRONE, S, tables={"rx"}, columns={"rx": ("ts", "nope")})
    with pytest.raises(LogFormatError,
                       match=r"columns given for table\(s\) \['tx'\] not requested"):
        iter_windows(DRONE, S, tables={"rx"}, columns={"tx": ("ts",)})
    with pytest.raises(LogFormatError, match="a collection of column names, not one string"):
        iter_windows(DRONE, S, tables={"rx"}, columns={"rx": "ts"})


def test_a_truncated_file_is_walked_once_with_a_warning_and_reads_as_read_log(
        tmp_path: Path) -> None:
    data = DRONE.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.6)])
    with pytest.warns(UserWarning, match="truncated or damaged .*no index"):
        windows = _windows(cut, S)
    with pytest.warns(UserWarning, match="truncated or damaged"):
        part = read_log(cut)
    assert 0 < len(part.rx) < len(read_log(DRONE).rx)
    _assert_windows_make(windows, {t: part.table(t) for t in TABLES})
    fixed = tmp_path / "fixed.mcap"
    recover(cut, fixed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = _windows(fixed, S)
    _assert_windows_make(again, _tables(fixed))
    _assert_windows_make(again, {t: part.table(t) for t in TABLES})


def test_the_first_window_comes_after_reading_only_the_chunks_it_needs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    small = _rechunked(DRONE, tmp_path / "small.mcap", 4096)
    read: list[int] = []
    original = stream._ChunkReader._records

    def counted(self: stream._ChunkReader, at: stream._ChunkAt) -> list[object]:
        read.append(at.offset)
        return original(self, at)

    monkeypatch.setattr(stream._ChunkReader, "_records", counted)
    windows = iter_windows(small, S)
    first = next(windows)
    assert first.end_ns - first.start_ns == S
    with open(small, "rb") as f:
        total = len(make_reader(f).get_summary().chunk_indexes)  # type: ignore[union-attr]
    # The chunks starting in the first second, and the jobs read ahead of them.
    assert 0 < len(read) <= 40 and total > 10 * len(read)
    windows.close()


def test_an_abandoned_pass_leaves_no_worker_thread_behind() -> None:
    before = threading.active_count()
    windows = iter_windows(DRONE, S)
    next(windows)
    windows.close()
    assert threading.active_count() == before


def test_a_batch_whose_rows_precede_its_log_time_is_refused(tmp_path: Path) -> None:
    records = list(_Stream(DRONE).records())
    truth = next(r.id for r in records if getattr(r, "topic", None) == "truth")
    moved = [dataclasses.replace(r, log_time=r.log_time + 5 * S)
             if isinstance(r, Message) and r.channel_id == truth else r for r in records]
    bad = tmp_path / "late.mcap"
    with open(bad, "wb") as out:
        _copy_records(iter(moved), Writer(out, compression=CompressionType.ZSTD))
    with pytest.raises(LogFormatError, match=r"late\.mcap: a truth row at t_ns \d+ precedes"):
        _windows(bad, S)


def test_a_damaged_chunk_of_an_indexed_log_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    offset = damaged_copy(DRONE, bad)
    with pytest.raises(LogFormatError, match=rf"bad\.mcap: the chunk at byte {offset} is damaged"):
        _windows(bad, S)


@pytest.mark.parametrize("window_ns", [0, -5, 1.5, True, None])
def test_a_window_must_be_a_positive_integer_of_ns(window_ns: object) -> None:
    with pytest.raises(LogFormatError, match="window_ns must be a positive integer"):
        iter_windows(DRONE, window_ns)  # type: ignore[arg-type]


def test_unknown_tables_missing_files_and_other_files_are_refused_at_the_call(
        tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match=r"unknown table\(s\) \['nope'\]"):
        iter_windows(DRONE, S, tables={"rx", "nope"})
    with pytest.raises(LogFormatError, match="missing.mcap does not exist"):
        iter_windows(tmp_path / "missing.mcap", S)
    text = tmp_path / "text.mcap"
    text.write_bytes(b"hello, this is not an MCAP file at all")
    with pytest.raises(LogFormatError, match="text.mcap is not an MCAP file"):
        iter_windows(text, S)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as out:
        w = Writer(out)
        w.start()
        cid = w.register_channel("x", "json", 0)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(LogFormatError, match="foreign.mcap is not a uwb-workbench log"):
        iter_windows(foreign, S)

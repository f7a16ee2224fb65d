"""MCAP log format: round trips, lossless raw channels, truncation and recovery, clear errors."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from tests.support.events import random_events
from tests.support.logfiles import damaged_copy
from tests.support.paths import DOCS, ROOT
from workbench.cli.log import main as log_main
from workbench.gateway.codec import format_line, parse_line
from workbench.gateway.ingest import EVENT_COLUMNS, TABLE_OF_KIND
from workbench.logformat.reader import iter_raw, read_log
from workbench.logformat.recover import recover
from workbench.logformat.schema import FORMAT_NAME, TABLES
from workbench.logformat.tables import empty_table
from workbench.logformat.writer import LogWriter
from workbench.model.errors import LogFormatError
from workbench.model.events import Boot, Event, Kind, Rejected, Role
from workbench.model.survey import parse_survey

T0_NS = 1_700_000_000_000_000_000
MS = 1_000_000
SURVEY = parse_survey(textwrap.dedent("""\
    version = 1
    name = "test-room"
    frame = "room"
    dimensions = 2

    [[node]]
    id = "A1"
    role = "anchor"
    position_m = [0.0, 0.0, 0.0]

    [[node]]
    id = "A2"
    role = "anchor"
    position_m = [4.0, 0.0, 0.0]

    [[node]]
    id = "S0"
    role = "sync"
    position_m = [2.0, 3.0, 0.0]
"""))


NOISE = b"$UWB,1,A1,garbage\xff\xfe*12AB\r\n"


class Recording:
    """A seeded multi-gateway recording, and what each line should decode to."""

    def __init__(self, seed: int = 3, n_per_gateway: int = 400) -> None:
        rng = np.random.default_rng(seed)
        self.chunks: list[tuple[str, int, bytes]] = []  # (gateway, t_ns, data) in write order
        self.expected: list[tuple[int, str, Event | Rejected]] = []  # (t_ns, gateway, parse)
        streams: dict[str, list[tuple[bytes, bool]]] = {}  # gateway -> (line, is a repeat)
        for g, node in (("gw1", "A1"), ("gw2", "A2"), ("gw3", "S0")):
            boot = Boot(node, 0, "fw1.2", Role.SYNC if node == "S0" else Role.ANCHOR, 16436)
            events = [boot, *random_events(rng, node, n_per_gateway, lseq0=1)]
            lines = [(format_line(e), False) for e in events]
            lines.insert(50, (NOISE, False))
            lines.insert(120, (lines[119][0], True))  # a line repeated at once
            streams[g] = lines
        # Interleave the gateways chunk by chunk, 2 ms of host time per chunk.
        t_ns = T0_NS
        cursors = {g: 0 for g in streams}
        while any(cursors[g] < len(streams[g]) for g in streams):
            for g, lines in streams.items():
                if cursors[g] >= len(lines):
                    continue
                k = int(rng.integers(1, 12))
                part = lines[cursors[g]:cursors[g] + k]
                cursors[g] += k
                t_ns += 2 * MS
                self.chunks.append((g, t_ns, b"".join(line for line, _ in part)))
                self.expected += [(t_ns, g, parse_line(line)) for line, rep in part if not rep]

    def write(self, path: Path, flush_every: int = 0) -> LogWriter:
        writer = LogWriter(path, survey=SURVEY, source="test", scenario_toml="seed = 3\n")
        for g in ("gw1", "gw2", "gw3"):
            writer.add_gateway(g, f"socket://host:{g[-1]}")
        for i, (g, t_ns, data) in enumerate(self.chunks):
            writer.write_raw(g, t_ns, data)
            if flush_every and i % flush_every == flush_every - 1:
                writer.flush()
        writer.close()
        return writer


def expected_table(rec: Recording, kind: Kind) -> pd.DataFrame:
    """Return the table ``kind`` as the codec sees each line (sorted by t_ns, stable)."""
    rows = []
    for t_ns, g, ev in rec.expected:
        if isinstance(ev, Rejected) or ev.kind is not kind:
            continue
        row: dict[str, object] = {"t_ns": t_ns, "gateway": g}
        for name, _ in EVENT_COLUMNS[kind]:
            value = getattr(ev, name)
            row[name] = (np.nan if name in ("rxp_dbm", "fpp_dbm", "cfo_ppm", "temp_c") else -1) \
                if value is None else (str(value) if isinstance(value, str) else value)
        rows.append(row)
    return pd.DataFrame(rows).sort_values("t_ns", kind="stable").reset_index(drop=True)


@pytest.fixture(scope="module")
def recording() -> Recording:
    return Recording()


@pytest.fixture(scope="module")
def log_path(recording: Recording, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("log") / "rec.mcap"
    recording.write(path, flush_every=40)
    return path


@pytest.mark.parametrize("kind", list(Kind))
def test_events_round_trip_to_the_values_parse_line_gives(
    recording: Recording, log_path: Path, kind: Kind
) -> None:
    log = read_log(log_path)
    got = log.table(TABLE_OF_KIND[kind])
    want = expected_table(recording, kind)
    assert len(got) == len(want) > 0
    for name in want.columns:
        g, w = got[name].to_numpy(), want[name].to_numpy()
        if g.dtype.kind == "f":
            np.testing.assert_array_equal(g, w.astype(float))  # exact: decimals survive JSON
        else:
            assert g.astype(str).tolist() == w.astype(str).tolist(), name


def test_tables_have_the_architecture_columns_and_dtypes(log_path: Path) -> None:
    log = read_log(log_path)
    for table, spec in TABLES.items():
        df = log.table(table)
        assert list(df.columns) == [name for name, _ in spec]
        empty = empty_table(table)
        assert df.dtypes.map(str).tolist() == empty.dtypes.map(str).tolist(), table
        assert df["t_ns"].is_monotonic_increasing
    assert isinstance(log.rx["gateway"].dtype, pd.CategoricalDtype)
    assert log.truth.empty and log.truth["t_ns"].dtype == np.int64


def test_table_columns_are_those_of_the_architecture_doc() -> None:
    doc = (DOCS / "architecture.md").read_text()
    documented = {}
    for line in doc.replace("\\|", "").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0].strip("`") in TABLES:
            names = re.sub(r"\([^)]*\)", "", cells[1])
            documented[cells[0].strip("`")] = [n.strip() for n in names.split(",")]
    assert documented == {t: [n for n, _ in spec] for t, spec in TABLES.items()}


def test_raw_channel_holds_every_chunk_exactly(recording: Recording, log_path: Path) -> None:
    got = [(c.gateway, c.t_ns, c.data, c.connection) for c in iter_raw(log_path)]
    assert got == [(g, t, d, 1) for g, t, d in recording.chunks]
    only = [c.data for c in read_log(log_path, tables={"truth"}).raw_chunks("gw2")]
    assert only == [d for g, _, d in recording.chunks if g == "gw2"]


def test_rejects_and_status_are_stored(recording: Recording, log_path: Path) -> None:
    log = read_log(log_path)
    reason = parse_line(NOISE).reason.value  # type: ignore[union-attr]
    assert log.rejects["line"].tolist() == [NOISE] * 3
    assert log.rejects["reason"].astype(str).tolist() == [reason] * 3
    assert log.rejects["gateway"].astype(str).tolist() == ["gw1", "gw2", "gw3"]
    final = log.status.groupby("gateway", observed=True).tail(1).set_index("gateway")
    assert final.loc["gw1", "duplicates"] == 1 and final.loc["gw1", reason] == 1
    assert final.loc["gw3", "port"] == "socket://host:3"
    n_lines = sum(1 for _, g, ev in recording.expected
                  if g == "gw1" and not isinstance(ev, Rejected))
    assert final.loc["gw1", "lines_ok"] == n_lines


def test_metadata_survey_and_scenario_travel_inside_the_file(log_path: Path) -> None:
    log = read_log(log_path)
    assert log.metadata["format_version"] == "1" and log.metadata["source"] == "test"
    assert log.survey == SURVEY and log.scenario_toml == "seed = 3\n"
    assert log.gateways == {"gw1": "socket://host:1", "gw2": "socket://host:2",
                            "gw3": "socket://host:3"}
    assert not log.truncated


def test_reparse_rebuilds_the_same_tables_from_the_raw_channels(log_path: Path) -> None:
    stored, again = read_log(log_path), read_log(log_path, reparse=True)
    for table in ("rx", "tx", "boot", "hb", "rejects", "status"):
        pd.testing.assert_frame_equal(stored.table(table), again.table(table))


def test_every_channel_has_a_json_schema_an_indexed_reader_lists(log_path: Path) -> None:
    with open(log_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count > 0
        topics = {c.topic: c for c in summary.channels.values()}
        for table in TABLES:
            ch = topics[table]
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            props = json.loads(schema.data)["properties"]
            assert "t_ns" in props
        assert topics["raw/gw1"].metadata == {"gateway": "gw1", "port": "socket://host:1"}
        for msg_schema, _, msg in reader.iter_messages(topics=["rx", "status"]):
            assert msg_schema is not None
            body = json.loads(msg.data)
            spec = json.loads(msg_schema.data)
            assert set(spec["required"]) <= set(body) <= set(spec["properties"])


def test_batches_span_at_most_the_window_of_host_time(tmp_path: Path) -> None:
    path = tmp_path / "slow.mcap"
    line_rng = np.random.default_rng(5)
    events = random_events(line_rng, "A1", 300)
    with LogWriter(path, source="test", batch_events=100) as w:
        w.add_gateway("gw1", "loop://")
        for i, ev in enumerate(events):  # 50 lines/s for 6 s of host time
            w.write_raw("gw1", T0_NS + i * 20 * MS, format_line(ev))
    with open(path, "rb") as f:
        spans = [(m.publish_time - m.log_time, len(json.loads(m.data)["t_ns"]))
                 for _, _, m in make_reader(f).iter_messages(topics=["rx", "tx", "hb"])]
    assert spans and all(span < 1_000_000_000 and n <= 100 for span, n in spans)
    status = read_log(path).status
    gaps = np.diff(status["t_ns"].to_numpy())
    assert len(status) >= 5 and np.all(gaps <= 1_000_000_000 + 20 * MS)


def test_truth_and_measurement_tables_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    n = 5000
    t = T0_NS + np.sort(rng.integers(0, 10**10, n))
    xyz = rng.normal(0, 3, (3, n))
    ranges = pd.DataFrame({"t_ns": t, "tag": "T1", "anchor": rng.choice(["A1", "A2"], n),
                           "range_m": rng.uniform(0, 9, n), "var_m2": 0.01})
    tdoa = pd.DataFrame({"t_ns": t, "tag": rng.choice(["T1", "T2"], n), "anchor_a": "A1",
                         "anchor_b": "A2", "ddiff_m": rng.normal(0, 2, n), "var_m2": np.nan})
    path = tmp_path / "truth.mcap"
    with LogWriter(path, source="sim") as w:
        w.write_truth(t, "T1", *xyz)
        w.write_ranges(ranges)
        w.write_tdoa(tdoa)
    with open(path, "rb") as f:
        spans = [m.publish_time - m.log_time for _, _, m in
                 make_reader(f).iter_messages(topics=["truth", "ranges", "tdoa"])]
    assert len(spans) >= 3 * 10 and max(spans) < 1_000_000_000  # 10 s of rows, 1 s batches
    log = read_log(path)
    np.testing.assert_array_equal(log.truth[["x_m", "y_m", "z_m"]].to_numpy().T, xyz)
    assert (log.truth["tag"] == "T1").all() and log.truth["t_ns"].tolist() == t.tolist()
    for name, df in (("ranges", ranges), ("tdoa", tdoa)):
        got = log.table(name)
        for col in df.columns:
            if df[col].dtype.kind == "f":  # exact, NaN where NaN was written
                np.testing.assert_array_equal(got[col].to_numpy(), df[col].to_numpy())
            else:
                assert got[col].astype(str).tolist() == df[col].astype(str).tolist(), col


def test_reconnects_number_the_raw_chunks_and_reach_the_status(tmp_path: Path) -> None:
    path = tmp_path / "link.mcap"
    lines = [format_line(e) for e in random_events(np.random.default_rng(2), "A1", 20)]
    with LogWriter(path, source="test") as w:
        w.add_gateway("gw1", "socket://h:1")
        w.write_raw("gw1", T0_NS, b"".join(lines[:5]) + lines[5][:10])
        w.mark_disconnect("gw1", T0_NS + MS, "socket disconnected")
        w.mark_reconnect("gw1", T0_NS + 2 * MS)
        w.write_raw("gw1", T0_NS + 3 * MS, b"".join(lines[6:]))
    assert [c.connection for c in iter_raw(path)] == [1, 2]
    log = read_log(path)
    last = log.status.iloc[-1]
    assert last["reconnects"] == 1 and last["lseq_gaps"] == 1 and last["lines_lost"] == 1
    assert len(log.rejects) == 1 and log.rejects["line"].iloc[0] == lines[5][:10]
    pd.testing.assert_frame_equal(log.status, read_log(path, reparse=True).status)


def _cut_copy(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def test_truncated_file_reads_up_to_the_cut_and_recovers(log_path: Path, tmp_path: Path) -> None:
    full = read_log(log_path)
    full_rows = set(map(tuple, full.rx[["t_ns", "lseq", "ts"]].to_numpy().tolist()))
    size = log_path.stat().st_size
    previous = -1
    counts = []
    for frac in (0.35, 0.5, 0.73, 0.9, 0.999):
        cut = _cut_copy(log_path, tmp_path / f"cut{frac}.mcap", int(size * frac))
        with pytest.warns(UserWarning, match="truncated or damaged"):
            part = read_log(cut)
        assert part.truncated and part.survey == SURVEY
        rows = set(map(tuple, part.rx[["t_ns", "lseq", "ts"]].to_numpy().tolist()))
        assert rows <= full_rows and len(rows) >= previous
        previous = len(rows)
        counts.append(len(rows))
        fixed = tmp_path / f"fixed{frac}.mcap"
        report = recover(cut, fixed)
        assert report.truncated and report.messages > 0
        with open(fixed, "rb") as f:  # a valid indexed file: the seeking reader takes it
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            assert summary.statistics.message_count == report.messages
            assert sum(1 for _ in reader.iter_messages()) == report.messages
        again = read_log(fixed)
        assert not again.truncated
        for table in TABLES:
            pd.testing.assert_frame_equal(again.table(table), part.table(table))
    # Early cuts lose the chunks after them; a cut in the index at the end loses no message.
    assert 0 < counts[0] < counts[2] < len(full_rows) and counts[-1] == len(full_rows)


def test_a_damaged_chunk_ends_the_read_there_with_a_warning(log_path: Path,
                                                           tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    damaged_copy(log_path, bad)
    with pytest.warns(UserWarning, match="truncated or damaged"):
        part = read_log(bad)
    assert part.truncated and 0 < len(part.rx) < len(read_log(log_path).rx)


def test_flush_makes_everything_before_it_survive_a_kill(recording: Recording,
                                                         tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    w = LogWriter(path, source="test")
    w.add_gateway("gw1", "loop://")
    gw1 = [(t, d) for g, t, d in recording.chunks if g == "gw1"]
    half = len(gw1) // 2
    for t, d in gw1[:half]:
        w.write_raw("gw1", t, d)
    w.flush()
    flushed = path.stat().st_size
    for t, d in gw1[half:]:
        w.write_raw("gw1", t, d)
    w.flush()
    cut = _cut_copy(path, tmp_path / "cut.mcap", flushed + (path.stat().st_size - flushed) // 2)
    with pytest.warns(UserWarning):
        log = read_log(cut)
    want = sum(1 for t, g, ev in recording.expected
               if g == "gw1" and t <= gw1[half - 1][0] and not isinstance(ev, Rejected)
               and ev.kind is Kind.RX)
    assert len(log.rx) == want
    w.close()


def test_recover_of_a_complete_file_copies_everything(log_path: Path, tmp_path: Path) -> None:
    report = recover(log_path, tmp_path / "copy.mcap")
    assert not report.truncated and report.detail == ""
    assert report.attachments == 2 and report.metadata == 1
    a, b = read_log(log_path), read_log(tmp_path / "copy.mcap")
    for table in TABLES:
        pd.testing.assert_frame_equal(a.table(table), b.table(table))


@pytest.mark.parametrize("content", [b"", b"MCA", b"hello world, not a log\n" * 10])
def test_non_mcap_input_is_refused_clearly(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(LogFormatError, match="is not an MCAP file"):
        read_log(path)
    with pytest.raises(LogFormatError, match="is not an MCAP file"):
        recover(path, tmp_path / "y.mcap")


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="nope.mcap does not exist"):
        read_log(tmp_path / "nope.mcap")


def _foreign_mcap(path: Path, metadata: dict[str, str] | None) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if metadata is not None:
            w.add_metadata(FORMAT_NAME, metadata)
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, 1, b'{"data": "hi"}', 1)
        w.finish()
    return path


def test_foreign_mcap_is_not_taken_for_a_log(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="is not a uwb-workbench log"):
        read_log(_foreign_mcap(tmp_path / "ros.mcap", None))


def test_unsupported_format_version_is_refused(tmp_path: Path) -> None:
    path = _foreign_mcap(tmp_path / "v2.mcap", {"format_version": "2", "source": "x"})
    with pytest.raises(LogFormatError, match="format_version '2'"):
        read_log(path)


def test_unwritable_path_names_the_path(tmp_path: Path) -> None:
    target = tmp_path / "missing-dir" / "out.mcap"
    with pytest.raises(LogFormatError, match=f"cannot create log {target}"):
        LogWriter(target, source="test")
    with pytest.raises(LogFormatError, match="cannot create log"):
        LogWriter(tmp_path, source="test")  # a directory


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_full_device_is_a_clear_error() -> None:
    with pytest.raises(LogFormatError, match="cannot write log /dev/full: No space left"):
        LogWriter("/dev/full", source="test")


def test_disk_full_mid_recording_keeps_what_was_written(tmp_path: Path) -> None:
    """A file-size limit stands in for a full disk: writes past it fail with EFBIG."""
    path = tmp_path / "full.mcap"
    script = textwrap.dedent(f"""
        import resource, signal
        from workbench.gateway.codec import format_payload
        from workbench.model.errors import LogFormatError
        from workbench.logformat.writer import LogWriter
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, resource.RLIM_INFINITY))
        lines = [format_payload("A1", i, "RX", ["RANGE", "T1", str(i % 256),
                                f"{{(i * 7919) % 2**40:010X}}", "-77.8", "-78.9", "4.905"])
                 for i in range(20000)]
        w = LogWriter({str(path)!r}, source="test")
        w.add_gateway("gw1", "loop://")
        try:
            for i in range(0, len(lines), 20):
                w.write_raw("gw1", {T0_NS} + i * 1_000_000, b"".join(lines[i:i + 20]))
                if i % 400 == 0:
                    w.flush()
            w.close()
        except LogFormatError as err:
            print("ERROR", err)
            w.close()
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert f"ERROR cannot write log {path}: File too large" in out.stdout, out.stderr
    with pytest.warns(UserWarning, match="truncated"):
        log = read_log(path)
    assert len(log.rx) > 0
    assert recover(path, tmp_path / "fixed.mcap").messages > 0


def test_writer_refuses_unknown_gateways_and_use_after_close(tmp_path: Path) -> None:
    w = LogWriter(tmp_path / "a.mcap", source="test")
    with pytest.raises(LogFormatError, match="gateway 'gwX' is not in"):
        w.write_raw("gwX", T0_NS, b"$")
    w.close()
    with pytest.raises(LogFormatError, match="is closed"):
        w.add_gateway("gw1", "loop://")
    with pytest.raises(LogFormatError, match="lacks column"):
        LogWriter(tmp_path / "b.mcap", source="t").write_ranges(pd.DataFrame({"t_ns": [1]}))


def test_uwb_log_info_summarises_and_recover_fixes(log_path: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert log_main(["info", str(log_path)]) == 0
    out = capsys.readouterr().out
    assert "survey     test-room" in out and "socket://host:1" in out
    assert "S0         sync (BOOT)" in out and "T2         tag (heard only)" in out
    assert f"rejects    {parse_line(NOISE).reason.value} 3" in out  # type: ignore[union-attr]
    cut = _cut_copy(log_path, tmp_path / "cut.mcap", log_path.stat().st_size // 2)
    assert log_main(["recover", str(cut), str(tmp_path / "ok.mcap")]) == 0
    assert log_main(["info", str(tmp_path / "nothing.mcap")]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def _sensor_frames(rng: np.random.Generator) -> dict[str, pd.DataFrame]:
    """Return one frame per sensor table: 1 kHz IMU, 40 Hz ToF and flow, 20 Hz barometer."""
    rates = {"accel": 1000, "gyro": 1000, "tof": 40, "flow": 40, "baro": 20}
    out = {}
    for table, hz in rates.items():
        n = 2 * hz  # two seconds
        cols: dict[str, object] = {"t_ns": T0_NS + np.arange(n) * (10**9 // hz), "tag": "T1"}
        for name, _ in TABLES[table][2:]:
            cols[name] = rng.standard_normal(n)
        out[table] = pd.DataFrame(cols)
    return out


def test_sensor_tables_round_trip_and_info_lists_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = _sensor_frames(np.random.default_rng(5))
    path = tmp_path / "flight.mcap"
    with LogWriter(path, source="test") as w:
        for table, df in frames.items():
            w.write_sensor(table, df)
    back = read_log(path)
    for table, df in frames.items():
        got = back.table(table)
        np.testing.assert_array_equal(got["t_ns"].to_numpy(), df["t_ns"].to_numpy())
        for name, _ in TABLES[table][2:]:
            np.testing.assert_array_equal(got[name].to_numpy(), df[name].to_numpy())
        assert set(got["tag"].astype(str)) == {"T1"}
    assert back.rx.empty and back.tdoa.empty
    assert log_main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "sensors    accel 2000 (1000.0 Hz), gyro 2000 (1000.0 Hz), tof 80 (40.0 Hz)" in out
    assert "duration   1.999 s" in out  # the sensor tables alone say how long the log lasts


def test_a_radio_log_has_empty_sensor_tables(log_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    log = read_log(log_path)
    assert log.accel.empty and log.baro.empty
    assert log_main(["info", str(log_path)]) == 0
    assert "sensors    none" in capsys.readouterr().out


def test_write_sensor_refuses_other_tables(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "a.mcap", source="t") as w:
        with pytest.raises(LogFormatError, match="'tdoa' is not a sensor table"):
            w.write_sensor("tdoa", pd.DataFrame({"t_ns": [1]}))
        with pytest.raises(LogFormatError, match="accel table lacks column"):
            w.write_sensor("accel", pd.DataFrame({"t_ns": [1], "tag": ["T1"]}))

"""Crazyflie uSD event log importer, on the real recording in data_samples/real/crazyflie-log05."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from tests.support.paths import REAL
from workbench.importers.anchors import parse_anchor_positions
from workbench.importers.crazyflie import import_crazyflie, read_crazyflie
from workbench.importers.flight import T0_NS
from workbench.importers.usdlog import parse_usd_log, read_usd_log
from workbench.logformat.reader import read_log
from workbench.model.errors import ImportFormatError
from workbench.solvers.tdoa import gate_physical, solve_tdoa

DATA = REAL / "crazyflie-log05"
LOG05, YAML = DATA / "log05", DATA / "anchor_positions.yaml"


@pytest.fixture(scope="module")
def raw() -> bytes:
    return LOG05.read_bytes()


@pytest.fixture(scope="module")
def cf():
    return read_crazyflie(LOG05, YAML)


def test_the_real_log_parses_with_the_documented_event_counts(raw: bytes) -> None:
    usd = parse_usd_log(raw)
    assert usd.version == 2
    assert [t.name for t in usd.types] == [
        "estTDOA", "estGyroscope", "estAcceleration", "estBarometer", "lhPosition"
    ]
    assert usd.count("estTDOA") == 2044
    assert usd.count("estGyroscope") == usd.count("estAcceleration") == 11457
    assert usd.count("estBarometer") == 573
    assert usd.count("lhPosition") == 1562
    tdoa = usd.events["estTDOA"]
    assert tdoa["idA"].dtype == np.uint8 and tdoa["distanceDiff"].dtype == np.float32
    # every event was consumed: the event sizes add up to the file minus header and CRC
    sizes = {t.name: t.size for t in usd.types}
    body = sum(sizes[name] * usd.count(name) for name in sizes)
    assert body == len(raw) - 4 - _header_length(raw)


def _header_length(raw: bytes) -> int:
    """Return the header size by walking it independently of the importer."""
    pos = 5
    (n_types,) = struct.unpack_from("<H", raw, 3)
    for _ in range(n_types):
        pos = raw.index(b"\0", pos + 2) + 1
        (n_vars,) = struct.unpack_from("<H", raw, pos)
        pos += 2
        for _ in range(n_vars):
            pos = raw.index(b"\0", pos) + 1
    return pos


def test_the_first_events_decode_to_their_bytes(raw: bytes) -> None:
    # The first event after the header is estGyroscope (id 7) at timestamp 0x08190E1B.
    usd = parse_usd_log(raw)
    start = _header_length(raw)
    tid, ts = struct.unpack_from("<HQ", raw, start)
    gyro = struct.unpack_from("<fff", raw, start + 10)
    assert tid == 7 and ts == 0x08190E1B
    assert usd.events["estGyroscope"]["timestamp_us"][0] == ts
    np.testing.assert_array_equal(
        [usd.events["estGyroscope"][f"gyro.{c}"][0] for c in "xyz"], np.float32(gyro)
    )


def test_timestamps_increase_and_truth_stays_at_the_origin(cf) -> None:
    assert np.all(np.diff(cf.tdoa["t_ns"].to_numpy()) >= 0)
    # The log starts at its first event (estGyroscope at 135_859_739 us since boot), at T0_NS.
    assert cf.tdoa["t_ns"].iloc[0] == T0_NS + (135_863_044 - 135_859_739) * 1000
    xyz = cf.truth[["x_m", "y_m", "z_m"]].to_numpy()
    assert np.all(np.linalg.norm(xyz, axis=1) < 0.01)


def test_a_flipped_byte_fails_the_crc(raw: bytes) -> None:
    bad = bytearray(raw)
    bad[len(raw) // 2] ^= 0x01  # inside the events; the structure still parses
    with pytest.raises(ImportFormatError, match="CRC-32 mismatch"):
        parse_usd_log(bytes(bad))


def test_a_corrupted_crc_fails(raw: bytes) -> None:
    bad = raw[:-4] + struct.pack("<I", zlib.crc32(raw[:-4]) ^ 1)
    with pytest.raises(ImportFormatError, match="CRC-32 mismatch"):
        parse_usd_log(bad)


@pytest.mark.parametrize("keep", [4, 100])
def test_a_file_cut_in_its_header_is_refused(raw: bytes, keep: int) -> None:
    with pytest.raises(ImportFormatError, match="truncated"):
        parse_usd_log(raw[:keep])


@pytest.mark.parametrize("keep", [300_000, 579_398, 579_401])
def test_a_file_cut_after_its_header_reads_up_to_the_cut_with_a_warning(
    raw: bytes, keep: int
) -> None:
    full = parse_usd_log(raw)
    with pytest.warns(UserWarning, match="truncated"):
        cut = parse_usd_log(raw[:keep])
    for name, cols in cut.events.items():  # a prefix of each type's events
        n = cut.count(name)
        assert n <= full.count(name)
        for var, values in cols.items():
            np.testing.assert_array_equal(values, full.events[name][var][:n])
    total = sum(cut.count(t.name) for t in cut.types)
    assert total == 27093 if keep > 579_397 else 0 < total < 27093


def test_a_cut_inside_an_event_says_truncated(raw: bytes) -> None:
    # Cut the first event after its 10-byte head, then append a valid CRC: only the structure
    # is wrong.
    start = _header_length(raw)
    cut = start + 10
    body = raw[:cut]
    with pytest.raises(ImportFormatError, match="truncated: the estGyroscope event"):
        parse_usd_log(body + struct.pack("<I", zlib.crc32(body)))


def test_bad_magic_and_version(raw: bytes) -> None:
    with pytest.raises(ImportFormatError, match="magic 0x00, expected 0xBC"):
        parse_usd_log(b"\0" + raw[1:])
    with pytest.raises(ImportFormatError, match="unsupported uSD log version 3"):
        parse_usd_log(raw[:1] + struct.pack("<H", 3) + raw[3:])


def _build(types: list[tuple[int, str, list[str]]], events: list[tuple[int, int, tuple]]) -> bytes:
    """Return a uSD log written with struct, independently of the importer."""
    out = bytearray(struct.pack("<BHH", 0xBC, 2, len(types)))
    codes = {}
    for tid, name, variables in types:
        out += struct.pack("<H", tid) + name.encode() + b"\0" + struct.pack("<H", len(variables))
        for v in variables:
            out += v.encode() + b"\0"
        codes[tid] = "".join(v[-2] for v in variables)
    for tid, ts, values in events:
        out += struct.pack("<HQ" + codes[tid], tid, ts, *values)
    return bytes(out) + struct.pack("<I", zlib.crc32(bytes(out)))


def test_every_struct_code_decodes_like_struct() -> None:
    types = [(3, "a", ["s(h)", "u(I)", "l(l)", "q(q)"]),
             (9, "b", ["x(d)", "ok(?)", "e(e)", "c(b)"])]
    events = [(3, 10, (-2, 4_000_000_000, -7, -(2**40))), (9, 11, (1.25, True, 0.5, -3)),
              (3, 12, (5, 1, 2**31 - 1, 2**50))]
    usd = parse_usd_log(_build(types, events))
    assert usd.count("a") == 2 and usd.count("b") == 1
    a, b = usd.events["a"], usd.events["b"]
    assert a["timestamp_us"].tolist() == [10, 12] and b["timestamp_us"].tolist() == [11]
    assert a["s"].tolist() == [-2, 5] and a["u"].tolist() == [4_000_000_000, 1]
    assert a["l"].tolist() == [-7, 2**31 - 1] and a["q"].tolist() == [-(2**40), 2**50]
    assert b["x"].tolist() == [1.25] and b["ok"].tolist() == [True]
    assert b["e"].tolist() == [0.5] and b["c"].tolist() == [-3]


def test_a_variable_without_a_struct_code_is_rejected() -> None:
    with pytest.raises(ImportFormatError, match="variable 'v\\(z\\)' of a"):
        parse_usd_log(_build([(1, "a", ["v(z)"])], []))


def test_missing_file() -> None:
    with pytest.raises(ImportFormatError, match="does not exist"):
        read_usd_log(DATA / "no-such-log")


def test_anchor_positions_parse(cf) -> None:
    assert cf.survey.dimensions == 3
    assert cf.survey.anchors == [f"A{i}" for i in range(8)]
    np.testing.assert_allclose(cf.survey.node("A0").position_m, (3.48, -2.80, 0.20), atol=1e-6)
    np.testing.assert_allclose(cf.survey.node("A7").position_m, (3.09, 3.56, 3.05), atol=1e-6)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("0:\n  x: 1\n  y: 2\n", "anchor 0 lacks z"),
        ("0:\n  x: 1\n  y: 2\n  z: abc\n", ":4: z is not a number"),
        ("anchors:\n  - 1\n", ":1: expected 'N:'"),
        ("0:\n  x: 1\n  y: 2\n  z: 3\n0:\n", ":5: anchor id 0 is repeated"),
        ("# nothing\n", "no anchors"),
    ],
)
def test_bad_anchor_yaml(text: str, match: str) -> None:
    with pytest.raises(ImportFormatError, match=match):
        parse_anchor_positions(text, "a.yaml")


def test_import_writes_a_log_that_reads_back(tmp_path: Path, cf) -> None:
    out = tmp_path / "cf.mcap"
    import_crazyflie(LOG05, YAML, out)
    back = read_log(out)
    assert back.survey is not None and back.survey.anchors == cf.survey.anchors
    assert len(back.tdoa) == 2044 and len(back.truth) == 1562
    np.testing.assert_array_equal(back.tdoa["t_ns"].to_numpy(), cf.tdoa["t_ns"].to_numpy())
    np.testing.assert_array_equal(back.tdoa["ddiff_m"].to_numpy(), cf.tdoa["ddiff_m"].to_numpy())
    assert list(back.tdoa["anchor_a"].astype(str)) == list(cf.tdoa["anchor_a"])


# -- solving the real data --------------------------------------------------------------------


def _pairs(cf) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (anchors (8, 3), t_ns, anchor index a, anchor index b, ddiff) of every TDoA row."""
    ids = cf.survey.anchors
    anchors = cf.survey.positions(ids)
    index = {a: i for i, a in enumerate(ids)}
    a = cf.tdoa["anchor_a"].map(index).to_numpy(dtype=np.int64)
    b = cf.tdoa["anchor_b"].map(index).to_numpy(dtype=np.int64)
    return anchors, cf.tdoa["t_ns"].to_numpy(), a, b, cf.tdoa["ddiff_m"].to_numpy()


def _windows(t_ns, a, b, dd, window_ns: int, step_ns: int):
    """Return padded (pair_a, pair_b, ddiff) of the rows in (end - window, end] per end time."""
    ends = np.arange(t_ns[0] + window_ns, t_ns[-1] + 1, step_ns)
    lo = np.searchsorted(t_ns, ends - window_ns, side="right")
    hi = np.searchsorted(t_ns, ends, side="right")
    width = int((hi - lo).max())
    idx = lo[:, None] + np.arange(width)
    used = idx < hi[:, None]
    idx = np.where(used, idx, 0)
    return (np.where(used, a[idx], -1), np.where(used, b[idx], -1),
            np.where(used, dd[idx], np.nan))


def _gross(cf, anchors, a, b, dd) -> np.ndarray:
    """Return a mask of the rows off by more than 1 m from what the truth position predicts.

    1 m is four times the spread (0.26 m) of the rest of this log's residuals at the truth.
    """
    p = cf.truth[["x_m", "y_m", "z_m"]].to_numpy().mean(axis=0)
    pred = np.linalg.norm(p - anchors[b], axis=1) - np.linalg.norm(p - anchors[a], axis=1)
    return np.abs(dd - pred) > 1.0


def test_the_physical_gate_rejects_every_wrap_outlier_and_nothing_else(cf) -> None:
    anchors, _, a, b, dd = _pairs(cf)
    gross = _gross(cf, anchors, a, b, dd)
    passed = gate_physical(anchors, a[None], b[None], dd[None])[0]
    wrap = np.abs(dd) > 10.0  # the 32-bit timestamp wrap fault: tens of metres
    assert int(wrap.sum()) == 24 and int((~passed).sum()) == 25 and int(gross.sum()) == 31
    assert not np.any(passed & wrap)  # every wrap outlier is rejected
    assert not np.any(~passed & ~gross)  # and no good measurement is


@pytest.mark.parametrize("window_s", [0.1, 0.2, 0.5])
def test_a_window_of_recent_pairs_puts_the_static_tag_at_the_origin(cf, window_s: float) -> None:
    # Bitcraze's own test of this log expects the final estimate within 0.4 m of (0, 0, 0).
    anchors, t_ns, a, b, dd = _pairs(cf)
    pa, pb, wdd = _windows(t_ns, a, b, dd, int(window_s * 1e9), 100_000_000)
    fixes = solve_tdoa(anchors, pa, pb, wdd, dims=3, sigma_m=0.15, loss="soft_l1",
                       f_scale_m=0.3, physical_gate_margin_m=0.0)
    dist = np.linalg.norm(fixes.xyz_m, axis=1)
    assert np.all(fixes.ok)
    assert dist[-1] < 0.4
    # and no window is dragged away by the outliers the gate let through (up to 7 m off)
    assert np.max(dist) < 0.6
    plain = solve_tdoa(anchors, pa, pb, wdd, dims=3, sigma_m=0.15)
    assert np.nanmax(np.linalg.norm(plain.xyz_m, axis=1)) > 5.0  # without them it fails

"""Property tests: uSD logs and UTIL CSVs cut anywhere or with flipped bits never pass silently.

A uSD log cut after its header reads as exactly the events before the cut, with a
warning; one cut inside its header is refused. A flipped bit is refused or read with a
warning (the CRC-32 catches every single-bit error; only a cut file has no CRC to check).
A CSV has no checksum: a cut that is not at a line end is refused, a cut at one reads
as the rows before it, and a flipped bit is refused or read, never a traceback.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.support import crazyflie_synth as cs
from workbench.importers.anchors import parse_util_survey
from workbench.importers.crazyflie import flight_columns
from workbench.importers.flight import build_flight
from workbench.importers.usdlog import UsdLog, parse_usd_log
from workbench.importers.util import parse_util_csv
from workbench.model.errors import ImportFormatError

STREAMS = cs.make_flight(11, duration_s=0.25)
USD = cs.usd_bytes(STREAMS)
HEADER, ORDER, ENDS = cs.usd_layout(STREAMS)
FULL = parse_usd_log(USD)
CSV_STREAMS = {k: v for k, v in STREAMS.items() if k not in ("estYawError", "estDistance")}
CSV = cs.util_csv(CSV_STREAMS)
ANCHORS = parse_util_survey(cs.util_survey_text())


def _parse(data: bytes) -> tuple[UsdLog, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        usd = parse_usd_log(data, "f")
    return usd, [str(w.message) for w in caught]


def test_the_fixture_is_what_the_properties_assume() -> None:
    assert len(USD) == ENDS[-1] + 4 and set(ORDER) == set(STREAMS) and len(ORDER) > 600


@settings(max_examples=300)
@given(st.integers(min_value=0, max_value=len(USD) - 1))
def test_a_cut_usd_log_reads_the_events_before_the_cut(keep: int) -> None:
    if keep < HEADER:
        with pytest.raises(ImportFormatError, match="truncated"):
            parse_usd_log(USD[:keep], "f")
        return
    usd, said = _parse(USD[:keep])
    assert len(said) == 1 and said[0].startswith("f: truncated (")
    whole = [ORDER[i] for i in np.flatnonzero(ENDS <= keep)]
    for name in STREAMS:
        n = whole.count(name)
        assert usd.count(name) == n
        for var, values in usd.events[name].items():
            np.testing.assert_array_equal(values, FULL.events[name][var][:n])


@settings(max_examples=300)
@given(st.lists(st.tuples(st.integers(0, len(USD) - 1), st.integers(0, 7)), min_size=1,
                max_size=3))
def test_a_usd_log_with_flipped_bits_is_refused_or_read_with_a_warning(
    flips: list[tuple[int, int]]
) -> None:
    bad = bytearray(USD)
    for pos, bit in flips:
        bad[pos] ^= 1 << bit
    if bytes(bad) == USD:
        return  # two flips of one bit undo each other
    try:
        usd, said = _parse(bytes(bad))
    except ImportFormatError as err:
        assert str(err).startswith("f:") and "\n" not in str(err)
        return
    assert said, "a damaged log was read without a warning"
    try:  # whatever was read goes on to the tables, or fails clearly
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            build_flight(flight_columns(usd, source="f"), ANCHORS, name="f", source="f")
    except ImportFormatError as err:
        assert "\n" not in str(err)


def _csv_tables(data: bytes) -> dict[str, pd.DataFrame]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = build_flight(parse_util_csv(data, "f.csv"), ANCHORS, name="f", source="f.csv")
    return {"tdoa": f.tdoa, "truth": f.truth, **f.sensors}


FULL_CSV = _csv_tables(CSV)
FIRST_ROW = CSV.index(b"\n") + 1


@settings(max_examples=150)
@given(st.integers(min_value=0, max_value=len(CSV) - 1))
def test_a_cut_csv_is_refused_unless_cut_at_a_line_end(keep: int) -> None:
    data = CSV[:keep]
    at_line_end = data.endswith((b"\n", b"\r"))
    if not at_line_end or keep <= FIRST_ROW + 1:
        with pytest.raises(ImportFormatError, match=r"f.csv(:\d+)?: ") as info:
            _csv_tables(data)
        assert "\n" not in str(info.value)
        return
    got = _csv_tables(data)
    rows = data.count(b"\n") + data.endswith(b"\r") - 1  # a cut between \r and \n ends a line
    assert len(got["accel"]) == min(rows, len(FULL_CSV["accel"]))
    for name, df in got.items():
        pd.testing.assert_frame_equal(df, FULL_CSV[name].iloc[: len(df)], check_exact=True)


@settings(max_examples=150)
@given(st.integers(0, len(CSV) - 1), st.integers(0, 7))
def test_a_csv_with_a_flipped_bit_is_refused_or_read_never_a_traceback(pos: int,
                                                                     bit: int) -> None:
    bad = bytearray(CSV)
    bad[pos] ^= 1 << bit
    try:
        got = _csv_tables(bytes(bad))
    except ImportFormatError as err:
        assert str(err).startswith("f.csv") and "\n" not in str(err)
        return
    assert len(got["tdoa"]) >= len(FULL_CSV["tdoa"]) - 1  # a digit changed, not the layout

"""The UTIL CSV importer: the file's layout, and a clear error for each kind of bad file."""

from __future__ import annotations

import pandas as pd
import pytest

from tests.support import crazyflie_synth as cs
from workbench.importers.anchors import parse_util_survey
from workbench.importers.flight import build_flight
from workbench.importers.util import parse_util_csv
from workbench.model.errors import ImportFormatError

ANCHORS = parse_util_survey(cs.util_survey_text())


@pytest.fixture(scope="module")
def lines() -> list[str]:
    text = cs.util_csv(cs.make_flight(3, duration_s=0.5, extra=False)).decode()
    return text.split("\r\n")[:-1]


def _tables(data: bytes) -> dict[str, pd.DataFrame]:
    f = build_flight(parse_util_csv(data, "f.csv"), ANCHORS, name="f", source="f.csv")
    return {"tdoa": f.tdoa, "truth": f.truth, **f.sensors}


def _csv(lines: list[str]) -> bytes:
    return ("\r\n".join(lines) + "\r\n").encode()


def _set(line: str, column: str, value: str) -> str:
    fields = line.split(",")
    fields[cs.CSV_COLUMNS.index(column)] = value
    return ",".join(fields)


def test_the_groups_are_padded_to_the_longest(lines: list[str]) -> None:
    tables = _tables(_csv(lines))
    assert len(lines) - 1 == len(tables["accel"]) == len(tables["gyro"]) == 500  # 1 kHz
    assert len(tables["tdoa"]) == 200 and len(tables["truth"]) == 50 and len(tables["tof"]) == 20


def test_column_order_line_endings_nan_padding_and_a_bom_do_not_matter(lines: list[str]) -> None:
    want = _tables(_csv(lines))
    order = list(reversed(range(len(cs.CSV_COLUMNS))))
    moved = [",".join(line.split(",")[i] for i in order) for line in lines]
    nan = [",".join(f if f else "nan" for f in line.split(",")) for line in lines]
    bom = b"\xef\xbb\xbf" + _csv(lines)
    for data in (_csv(moved), ("\n".join(lines) + "\n").encode(), _csv(nan), bom):
        got = _tables(data)
        for name, df in want.items():
            pd.testing.assert_frame_equal(got[name], df, check_exact=True)


def test_a_csv_without_pose_rows_imports_without_truth(lines: list[str]) -> None:
    cleared = [lines[0]] + [_set_many(line, cs.CSV_COLUMNS[19:], "") for line in lines[1:]]
    with pytest.warns(UserWarning, match="f.csv: the CSV has no pose rows: no truth table"):
        assert _tables(_csv(cleared))["truth"].empty


def _set_many(line: str, columns: tuple[str, ...] | list[str], value: str) -> str:
    for c in columns:
        line = _set(line, c, value)
    return line


def _bad_cases(lines: list[str]) -> list[tuple[bytes, str]]:
    row = 5  # file line 6
    def edit(column: str, value: str) -> bytes:
        out = list(lines)
        out[row] = _set(out[row], column, value)
        return _csv(out)
    return [
        (_csv(lines)[:-7], r"f.csv: truncated: the last line ends without a newline"),
        (_csv(lines[:row] + [lines[row] + ",1"] + lines[row + 1:]),
         r"f.csv:6: 28 fields, the header has 27"),
        (_csv(lines[:-1] + [lines[-1][:-40]]), r"f.csv:501: \d+ fields, the header has 27 "
                                                 r"\(the file is cut there\)"),
        (edit("acc_y", "0.1x"), r"f.csv:6: acc_y is not a number: '0.1x'"),
        (edit("t_acc", ""), r"f.csv:6: a value without its time in t_acc, acc_x"),
        (edit("gyro_z", ""), r"f.csv:6: a time without all its values in t_gyro"),
        (edit("idB", "2.5"), r"f.csv:6: idB 2.5 is not an anchor id"),
        (edit("idA", "-1.0"), r"f.csv:6: idA -1.0 is not an anchor id"),
        (edit("idA", "9.0"), r"f.csv: a TDoA sample names anchor id\(s\) \[9\] that the survey"),
        (_csv([lines[0].replace("t_baro", "t_bar")] + lines[1:]),
         r"f.csv: not a UTIL CSV: the header lacks t_baro"),
        (_csv([lines[0]] + [_set(line, "t_tdoa", "") for line in lines[1:]]),
         r"a value without its time in t_tdoa"),
        (_csv(lines[:3]).replace(b"0.", b"\xb0.", 1), r"f.csv:2: byte \d+ is not ASCII"),
        (b"", r"f.csv: truncated"),
        (b"\r\n\r\n", r"f.csv: empty file"),
    ]


def test_each_bad_csv_gets_a_one_line_error_naming_the_file_and_line(lines: list[str]) -> None:
    for data, match in _bad_cases(lines):
        with pytest.raises(ImportFormatError, match=match) as info:
            _tables(data)
        assert "\n" not in str(info.value)


def test_a_csv_whose_tdoa_group_is_empty_is_refused(lines: list[str]) -> None:
    cleared = [lines[0]] + [_set_many(line, cs.CSV_COLUMNS[:4], "") for line in lines[1:]]
    with pytest.raises(ImportFormatError, match="f.csv: the CSV has no TDoA rows"):
        _tables(_csv(cleared))

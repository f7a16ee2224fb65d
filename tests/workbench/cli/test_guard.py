"""The command lines' shared wrapper: errors and warnings as one line, never a traceback."""

from __future__ import annotations

import logging
import warnings

import pytest

from workbench.cli.guard import exit_status_help, guarded
from workbench.model.errors import LogFormatError


def test_a_known_error_is_one_line_and_the_given_status(capsys: pytest.CaptureFixture[str]) -> None:
    def fail() -> int:
        raise LogFormatError("x.mcap is not an MCAP file")

    assert guarded(fail, error_status=2) == 2
    assert capsys.readouterr().err == "error: x.mcap is not an MCAP file\n"


def test_an_os_error_and_ctrl_c_are_one_line_too(capsys: pytest.CaptureFixture[str]) -> None:
    def missing() -> int:
        raise FileNotFoundError(2, "No such file or directory", "out/x.csv")

    def interrupted() -> int:
        raise KeyboardInterrupt

    assert guarded(missing) == 1
    assert capsys.readouterr().err == "error: [Errno 2] No such file or directory: 'out/x.csv'\n"
    assert guarded(interrupted) == 130
    assert capsys.readouterr().err == "error: interrupted\n"


def test_library_warnings_print_as_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    def warn() -> int:
        warnings.warn("log.mcap is truncated; read up to the cut", stacklevel=1)
        return 0

    assert guarded(warn) == 0
    assert capsys.readouterr().err == "warning: log.mcap is truncated; read up to the cut\n"


def test_logged_warnings_print_as_one_line_once(capsys: pytest.CaptureFixture[str]) -> None:
    def warn_twice() -> int:
        for _ in range(2):  # say, two methods over one log
            logging.getLogger("workbench.clocks.noise").warning(
                "anchor %s: %d SYNCs are too few to identify its clock", "A3", 0)
        logging.getLogger("someone.else").warning("not ours")
        return 0

    assert guarded(warn_twice) == 0
    assert capsys.readouterr().err == (
        "warning: anchor A3: 0 SYNCs are too few to identify its clock\n")


def test_an_unexpected_exception_is_not_swallowed() -> None:
    def bug() -> int:
        raise ZeroDivisionError

    with pytest.raises(ZeroDivisionError):
        guarded(bug)


def test_exit_statuses_are_listed_one_per_entry_with_long_texts_wrapped_under_their_text() -> None:
    long = "the gate fails: a metric regressed, or an entry has no run (unless --allow-missing)"
    text = exit_status_help([(0, "done"), (130, long)])
    lines = text.splitlines()
    assert lines[:2] == ["exit status:", "  0    done"]
    assert lines[2].startswith("  130  the gate fails:") and len(lines) == 4
    assert lines[3].startswith(" " * 7) and lines[3][7] != " " and max(map(len, lines)) <= 78
    assert " ".join(line[7:] for line in lines[2:]) == long  # wrapped at spaces only

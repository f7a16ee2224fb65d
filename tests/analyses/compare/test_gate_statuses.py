"""The gate's exit statuses through ``uwb-compare``: no gate passes on nothing.

A baseline of two fast methods over two sample logs (10 s each) is gated by command lines
that drop a method, drop a log, rename the methods, point at another corpus, or feed a
log whose bytes changed; each gets the exit status and stderr lines the docs promise.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.paths import SAMPLES
from workbench.cli.compare import main
from workbench.logformat.recover import recover

P100 = SAMPLES / "paper-tdoa-100ms.mcap"
P300 = SAMPLES / "paper-tdoa-300ms.mcap"
DRONE = SAMPLES / "drone-flight.mcap"
FAST = ["--method", "tdoa-kf", "--method", "tdoa-chan"]
COMMON = ["--window", "0:10", "--jobs", "1"]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return a baseline of tdoa-kf and tdoa-chan over the 100 ms and 300 ms samples."""
    path = tmp_path_factory.mktemp("gate") / "b.json"
    assert main([str(P100), str(P300), *FAST, *COMMON, "--save-baseline", str(path)]) == 0
    return path


def _gate(capsys: pytest.CaptureFixture[str], baseline: Path, logs: list[Path],
          *args: str) -> tuple[int, str, list[str]]:
    """Return (exit status, stdout, stderr lines) of gating ``logs`` against ``baseline``."""
    capsys.readouterr()
    status = main([*map(str, logs), *COMMON, "--baseline", str(baseline), *args])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return status, out, err.splitlines()


def _starting(lines: list[str], prefix: str) -> list[str]:
    return [line for line in lines if line.startswith(prefix)]


def test_an_identical_rerun_passes(capsys: pytest.CaptureFixture[str], baseline: Path) -> None:
    status, out, err = _gate(capsys, baseline, [P100, P300], *FAST)
    assert status == 0
    assert "28 checks against the baseline: 28 same" in out
    assert not _starting(err, "missing: ") and not _starting(err, "note: ")


def test_a_baseline_entry_that_no_run_matches_fails_the_gate(
        capsys: pytest.CaptureFixture[str], baseline: Path) -> None:
    status, out, err = _gate(capsys, baseline, [P100, P300], "--method", "tdoa-kf")
    assert status == 1
    assert _starting(err, "missing: ") == [
        f"missing: {log.name} tdoa-chan: in the baseline, but no run of this comparison "
        "matches it" for log in (P100, P300)]
    assert "16 checks against the baseline: 14 same, 2 missing" in out
    assert not _starting(err, "regression: ")


def test_a_log_left_out_of_the_corpus_fails_the_gate(
        capsys: pytest.CaptureFixture[str], baseline: Path) -> None:
    status, _, err = _gate(capsys, baseline, [P100], *FAST)
    assert status == 1
    assert _starting(err, "missing: ") == [
        f"missing: {P300.name} {label}: in the baseline, but its log is not in this comparison"
        for label in ("tdoa-kf", "tdoa-chan")]


def test_allow_missing_turns_missing_entries_into_notes(
        capsys: pytest.CaptureFixture[str], baseline: Path) -> None:
    status, out, err = _gate(capsys, baseline, [P100], "--method", "tdoa-kf", "--allow-missing")
    assert status == 0
    assert not _starting(err, "missing: ")
    notes = _starting(err, "note: ")
    assert len(notes) == 3 and all(n.endswith("(--allow-missing)") for n in notes)
    assert "10 checks against the baseline: 7 same, 3 missing" in out


def test_a_run_without_a_baseline_entry_stays_a_note(
        capsys: pytest.CaptureFixture[str], baseline: Path) -> None:
    status, out, err = _gate(capsys, baseline, [P100, P300, DRONE], *FAST)
    assert status == 0
    assert _starting(err, "note: ") == [
        f"note: {DRONE.name} {label}: no baseline entry to compare with"
        for label in ("tdoa-kf", "tdoa-chan")]
    assert "28 checks against the baseline: 28 same" in out


@pytest.mark.parametrize(("logs", "args", "message"), [
    ([P100, P300], ["--method", "tdoa"],
     "error: no run matches an entry of baseline {b}: it holds tdoa-chan, tdoa-kf, this "
     "comparison runs tdoa; give the --method it was saved with"),
    ([DRONE], FAST,
     "error: no log of this comparison (drone-flight.mcap) is in baseline {b}, which holds "
     "paper-tdoa-100ms.mcap, paper-tdoa-300ms.mcap; give the logs it was saved from"),
])
def test_nothing_matched_is_an_error_before_any_replay(
        capsys: pytest.CaptureFixture[str], baseline: Path, logs: list[Path], args: list[str],
        message: str) -> None:
    status, out, err = _gate(capsys, baseline, logs, *args)
    assert status == 2 and out == ""
    assert err == [message.format(b=baseline)]  # one line, and no progress bar: nothing ran


@pytest.fixture()
def changed(tmp_path: Path) -> Path:
    """Return a rewritten copy of the 100 ms sample: same messages, other bytes."""
    path = tmp_path / "changed" / P100.name
    path.parent.mkdir()
    recover(P100, path)
    assert path.read_bytes() != P100.read_bytes()
    return path


def test_a_log_whose_content_changed_is_refused(
        capsys: pytest.CaptureFixture[str], baseline: Path, changed: Path, tmp_path: Path) -> None:
    status, _, err = _gate(capsys, baseline, [changed, P300], *FAST, "--out",
                           str(tmp_path / "out"))
    assert status == 2
    assert _starting(err, "error: ") == [
        f"error: {P100.name}: not the same content (sha256) as when baseline {baseline} was "
        "saved; gate the logs it was saved from, save a new baseline, or pass "
        "--allow-changed-logs"]
    assert err[-1].startswith("error: ") and not _starting(err, "missing: ")
    # the run's own tables are still written; the comparison is not
    assert (tmp_path / "out" / "metrics.csv").exists()
    assert not (tmp_path / "out" / "comparison.csv").exists()


def test_allow_changed_logs_compares_a_changed_log_with_a_note(
        capsys: pytest.CaptureFixture[str], baseline: Path, changed: Path) -> None:
    status, out, err = _gate(capsys, baseline, [changed, P300], *FAST, "--allow-changed-logs")
    assert status == 0
    assert _starting(err, "note: ") == [
        f"note: {P100.name}: the log's content differs from the baseline's (sha256); "
        "compared anyway"]
    assert "28 checks against the baseline: 28 same" in out  # same messages, same fixes

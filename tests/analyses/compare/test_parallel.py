"""Parallel corpus runs: a process pool and a Dask cluster give the numbers of a serial run."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from analyses.compare.parallel import ParallelError, check_scheduler, run_parallel
from analyses.compare.run import TIMING_COLUMNS, CompareResult, Window, build_runs, compare
from tests.support.paths import SAMPLES
from workbench.cli.compare import main

SAMPLES = SAMPLES
LOGS = [SAMPLES / "paper-tdoa-100ms.mcap", SAMPLES / "paper-tdoa-300ms.mcap",
        SAMPLES / "drone-flight.mcap"]
RUNS = build_runs(["tdoa-kf", "tdoa-chan"])
WINDOW = Window(0.0, 15.0)


@pytest.fixture(scope="module")
def serial() -> CompareResult:
    """The corpus replayed in this process, one log after another."""
    return compare(LOGS, RUNS, window=WINDOW, jobs=1)


def _same_numbers(a: CompareResult, b: CompareResult) -> None:
    drop = list(TIMING_COLUMNS)
    pd.testing.assert_frame_equal(a.table.drop(columns=drop), b.table.drop(columns=drop))
    pd.testing.assert_frame_equal(a.tracks, b.tracks)
    for ra, rb in zip(a.results, b.results, strict=True):
        assert ra.name == rb.name and ra.sha256 == rb.sha256
        for ma, mb in zip(ra.runs, rb.runs, strict=True):
            pd.testing.assert_frame_equal(ma.fixes, mb.fixes)


def test_run_parallel_keeps_the_input_order_and_reports_every_item() -> None:
    seen: list[tuple[int, int]] = []
    got = run_parallel(math.factorial, [12, 3, 7, 1], jobs=2,
                       on_done=lambda done, total, _: seen.append((done, total)))
    assert got == [479001600, 6, 5040, 1]
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]


def test_an_exception_in_a_worker_is_raised_in_the_caller() -> None:
    with pytest.raises(ValueError, match="not defined for negative"):
        run_parallel(math.factorial, [3, -1], jobs=2)


def test_a_process_pool_gives_the_same_numbers_as_in_series(serial: CompareResult) -> None:
    assert len(serial.table) == 4 * len(RUNS) and not serial.failures
    _same_numbers(serial, compare(LOGS, RUNS, window=WINDOW, jobs=2))


def test_a_dask_cluster_on_loopback_gives_the_same_numbers(serial: CompareResult) -> None:
    from dask.distributed import LocalCluster

    cluster = LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                           host="127.0.0.1", dashboard_address=None)
    try:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        done: list[str] = []
        result = compare(LOGS, RUNS, window=WINDOW, scheduler=cluster.scheduler_address,
                         on_done=lambda i, n, r: done.append(r.name))
    finally:
        cluster.close()
    assert sorted(done) == sorted(p.name for p in LOGS)
    _same_numbers(serial, result)


def test_bad_jobs_and_scheduler_addresses_are_refused() -> None:
    with pytest.raises(ParallelError, match="jobs must be at least 1, got 0"):
        run_parallel(abs, [1, 2], jobs=0)
    for bad in ("localhost:8786", "tcp://host", "tcp://:8786"):
        with pytest.raises(ParallelError, match="must look like tcp://HOST:PORT"):
            check_scheduler(bad)
    assert check_scheduler("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786"


def test_an_unreachable_scheduler_is_one_error_line(capsys) -> None:
    # port 1 on loopback: nothing listens there, the connection is refused until the timeout
    with pytest.raises(ParallelError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:1"):
        run_parallel(abs, [1], scheduler="tcp://127.0.0.1:1", connect_timeout_s=1.0)
    assert main([str(LOGS[0]), "--method", "tdoa-chan", "--scheduler", "tcp://host"]) == 2
    assert capsys.readouterr().err.startswith("error: scheduler 'tcp://host' must look like")

"""The solve stage on worker processes gives the serial result, bit for bit."""

from __future__ import annotations

import pandas as pd
import pytest

from tests.support.paths import SAMPLES
from tests.support.tdoa_synth import SQUARE_ANCHORS, make_log
from workbench.cli.replay import main
from workbench.pipelines import pool
from workbench.replay.run import replay


def test_worker_processes_give_the_serial_fixes() -> None:
    lg = make_log(41, anchors=SQUARE_ANCHORS,
                  tags={"T1": (2.0, 3.0, 0.0), "T2": (4.5, 1.0, 0.0)}, duration_s=20.0)
    # 400 frames in chunks of 16: every wave has at least MIN_CHUNKS chunks for the pool.
    serial = replay(lg, "tdoa-kf", config={"solver": {"chunk": 16, "workers": 1}}).estimates
    assert pool.workers_for(2, len(serial) // 16) == 2
    try:
        parallel = replay(lg, "tdoa-kf", config={"solver": {"chunk": 16, "workers": 2}}).estimates
    finally:
        pool.shutdown()
    assert (serial["status"] == "ok").mean() > 0.95
    pd.testing.assert_frame_equal(parallel, serial)


def test_small_solves_and_one_worker_stay_in_this_process() -> None:
    assert pool.workers_for(0, pool.MIN_CHUNKS - 1) == 1
    assert pool.workers_for(1, 100) == 1
    assert pool.workers_for(3, 2 * pool.MIN_CHUNKS) == 3


def test_negative_workers_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    lg_path = str(SAMPLES / "paper-tdoa-100ms.mcap")
    assert main([lg_path, "--method", "tdoa-kf", "--no-rerun", "--workers", "-1"]) == 1
    assert capsys.readouterr().err.strip() == "error: --workers must be >= 0, got -1"

"""The live pipeline in a process of its own: it runs the same path as in-process (the same
fixes published), a process that dies is reported in one line while the writer's puts go
on, and a stalled one never blocks a put (the oldest batches are dropped and counted)."""

from __future__ import annotations

import logging
import os
import signal
import time

import pytest

from tests.support.live_windows import raw_batches
from tests.support.paths import SAMPLES
from workbench.gateway.ingest import Batch
from workbench.live.outputs import LiveOutputs
from workbench.logformat.reader import read_survey
from workbench.model.survey import Survey
from workbench.replay.live import LiveFeed, LivePipeline
from workbench.replay.live_process import LiveProcess, LiveProcessError, LiveSpec

LOG = SAMPLES / "paper-tdoa-100ms.mcap"
SECONDS = 6


def _survey() -> Survey:
    survey = read_survey(LOG)
    assert survey is not None
    return survey


def _batches() -> list[Batch]:
    """Return the first SECONDS of the sample's reads, parsed as the recorder's writer does."""
    return list(raw_batches(LOG, SECONDS))


def _wait(cond: object, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:  # type: ignore[operator]
        time.sleep(0.02)


def test_the_live_process_publishes_the_fixes_of_the_pipeline_in_process() -> None:
    batches = _batches()
    feed = LiveFeed()
    pipeline = LivePipeline(_survey(), ["tdoa-kf"], LiveOutputs([]))
    for b in batches:
        feed.put(b)
    tables, end = feed.window(closing=True)
    pipeline.push(tables["rx"], tables["tx"], tables["boot"], end)
    pipeline.close()
    proc = LiveProcess(LiveSpec(_survey(), ("tdoa-kf",))).start()
    for b in batches:
        proc.put(b)
    proc.finish()
    assert proc.error is None and proc.report is not None
    assert pipeline.published > SECONDS * 5  # the tag sends 10 frames a second
    assert proc.report.status.published == pipeline.published
    assert len(proc.report.latency_ms) == pipeline.published
    assert proc.input_dropped() == 0 and proc.report.status.error is None


def test_a_live_process_that_dies_is_one_error_line_and_puts_go_on(
        caplog: pytest.LogCaptureFixture) -> None:
    proc = LiveProcess(LiveSpec(_survey(), ("tdoa-kf",))).start()
    with caplog.at_level(logging.ERROR, logger="workbench"):
        os.kill(proc.pid or 0, signal.SIGKILL)
        _wait(lambda: proc.error is not None)
        started = time.perf_counter()
        for b in _batches():
            proc.put(b)
        assert time.perf_counter() - started < 1.0
        proc.finish(timeout_s=5.0)
    assert proc.error == f"the live process ended (exit code {-signal.SIGKILL})"
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [f"live output stopped: {proc.error}; the recording goes on"]


def test_a_stalled_live_process_never_blocks_a_put_and_the_drops_are_counted() -> None:
    batches = _batches()
    proc = LiveProcess(LiveSpec(_survey(), ("tdoa-kf",)), capacity=50).start()
    os.kill(proc.pid or 0, signal.SIGSTOP)
    try:
        longest = 0.0
        for _ in range(20):  # far more than the pipe and the queue hold
            for b in batches:
                t0 = time.perf_counter()
                proc.put(b)
                longest = max(longest, time.perf_counter() - t0)
        assert longest < 0.05
        assert proc.dropped_batches > 0 and proc.dropped_lines > 0
    finally:
        proc.finish(timeout_s=1.0)
    assert proc.error is not None and "did not end within 1 s (stalled); killed" in proc.error
    assert proc.report is None


def test_a_method_that_cannot_run_live_is_the_start_error() -> None:
    with pytest.raises(LiveProcessError, match="tdoa-rts cannot run live"):
        LiveProcess(LiveSpec(_survey(), ("tdoa-rts",))).start()

"""Tests of a recording session run in-process: silence, reconnect bookkeeping, results."""

from __future__ import annotations

import logging
import os
import time
import tty
from pathlib import Path

import pytest

from recorders.errors import RecorderError
from recorders.ports import PortSpec
from recorders.session import RecordConfig, Recorder
from tests.support.gateway_lines import node_lines
from workbench.logformat.reader import read_log


def test_a_silent_gateway_is_flagged_and_still_gets_status_rows(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    lines = node_lines("A1", (40,), 1000.0).lines
    cfg = RecordConfig(out=tmp_path / "quiet.mcap", ports=(PortSpec("g1", os.ttyname(slave)),),
                       silent_after_s=0.4)
    rec = Recorder(cfg)
    rec.start()
    try:
        os.write(master, b"".join(lines[:20]))
        time.sleep(0.2)
        assert rec.snapshot().gateways[0].state == "connected"
        with caplog.at_level(logging.WARNING, logger="recorders"):
            time.sleep(1.8)  # silent: longer than silent_after_s and a status period
            view = rec.snapshot().gateways[0]
            assert view.state == "silent" and view.silent_s >= 1.7
            t_silent_end = time.time_ns()
            os.write(master, b"".join(lines[20:]))
            time.sleep(0.3)
            assert rec.snapshot().gateways[0].state == "connected"
        assert any("g1: no data for" in r.getMessage() for r in caplog.records)
        assert any("g1: data again" in r.getMessage() for r in caplog.records)
    finally:
        result = rec.finish()
        os.close(slave)
        os.close(master)
    assert result.error is None and result.gateways["g1"].lines_ok == 40
    status = read_log(cfg.out).status
    # The writer adds a status row each second while no byte arrives (>= 1 s after the last);
    # while bytes flow the log writer adds its own, so these rows come from the silence.
    quiet_rows = status[(status["t_ns"] < t_silent_end) & (status["lines_ok"] == 20)]
    assert len(quiet_rows) >= 1


def test_a_session_needs_a_port(tmp_path: Path) -> None:
    with pytest.raises(RecorderError, match="no port to record"):
        Recorder(RecordConfig(out=tmp_path / "x.mcap", ports=()))

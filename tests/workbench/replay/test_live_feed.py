"""The live feed's watermark: rows are released once every gateway has been read past them;
a read that found nothing (an empty batch) counts, so a quiet gateway does not hold the
others back; rows at a gateway's latest read time are released with it. Its windows' columns
(arrays, no DataFrame) give the stream the fixes a DataFrame gives."""

from __future__ import annotations

import pandas as pd

from tests.support.live_windows import feed_windows
from tests.support.paths import SAMPLES
from workbench.gateway.ingest import Batch, GatewayIngest
from workbench.live.outputs import LiveOutputs
from workbench.logformat.reader import read_survey
from workbench.replay.live import LiveFeed, LivePipeline

LINE = b"$UWB,1,A1,13,RX,RANGE,T3,1,8219833489,-85.0,-86.9,-3.151*38B1\r\n"


def _rows(gateway: str, t_ns: int) -> Batch:
    return GatewayIngest(gateway, gateway).feed(t_ns, LINE)


def test_an_idle_read_of_a_quiet_gateway_releases_the_others_rows() -> None:
    feed = LiveFeed()
    feed.put(_rows("g2", 50))
    feed.put(_rows("g1", 100))
    tables, end = feed.window()
    assert end == 51 and list(tables["rx"]["t_ns"]) == [50]  # g1's row waits for g2
    assert feed.arrived.is_set()
    feed.put(Batch("g2", 120, {}))  # g2 was read until 120 and had nothing
    tables, end = feed.window()
    assert end == 101 and list(tables["rx"]["t_ns"]) == [100]
    assert str(tables["rx"].table["gateway"].dtype) == "category"
    feed.put(_rows("g2", 90))  # older than a window handed on: left out, counted
    feed.window()
    assert feed.late_rows == 1 and feed.dropped_lines == 0


def test_the_feeds_arrays_give_the_fixes_of_the_same_windows_as_dataframes() -> None:
    # the feed hands the stream its columns as arrays (Columns.prepared) and builds no
    # DataFrame: the fixes are those of the same windows handed on as DataFrames, to the bit
    log = SAMPLES / "paper-tdoa-100ms.mcap"
    survey = read_survey(log)
    assert survey is not None
    feed = LiveFeed()
    arrays, frames = (LivePipeline(survey, ["tdoa-kf"], LiveOutputs([])) for _ in range(2))
    arrays.keep = frames.keep = True
    for tables, end in feed_windows(log, feed, 4.0):
        arrays.push(tables["rx"], tables["tx"], tables["boot"], end)
        frames.push(tables["rx"].table, tables["tx"].table, tables["boot"].table, end)
    assert arrays.published == frames.published > 20
    pd.testing.assert_frame_equal(pd.concat(arrays.estimates), pd.concat(frames.estimates),
                                  check_exact=True)

"""The live feed's watermark: rows are released once every gateway has been read past them;
a read that found nothing (an empty batch) counts, so a quiet gateway does not hold the
others back; rows at a gateway's latest read time are released with it."""

from __future__ import annotations

from workbench.gateway.ingest import Batch, GatewayIngest
from workbench.replay.live import LiveFeed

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

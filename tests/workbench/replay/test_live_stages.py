"""Where a live fix's time goes: the stamps of each report's batch travel with its rows
through the feed, and the stages of a fix add up to its latency (first report ->
published) exactly."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tests.support.live_windows import feed_windows
from tests.support.paths import SAMPLES
from workbench.gateway.ingest import Batch, GatewayIngest
from workbench.live.outputs import LiveOutputs
from workbench.logformat.reader import read_survey
from workbench.replay.live import LiveFeed, LivePipeline
from workbench.replay.live_stages import STAGES, FixStages, stages_line

LOG = SAMPLES / "paper-tdoa-100ms.mcap"
LINE = b"$UWB,1,A1,13,RX,RANGE,T3,1,8219833489,-85.0,-86.9,-3.151*38B1\r\n"


def test_the_stages_of_a_fix_are_its_steps_and_add_up_to_its_latency() -> None:
    ms = 1_000_000
    st = FixStages()
    rx = pd.DataFrame({"t_ns": [100 * ms, 130 * ms, 140 * ms], "frame": ["RANGE", "RANGE", "SYNC"],
                       "src": ["T1", "T1", "S0"], "seq": [7, 7, 3]})
    stamps = {k: np.array(v) * ms for k, v in (("put_ns", [104, 135, 141]),
                                               ("sent_ns", [106, 138, 142]),
                                               ("recv_ns", [110, 150, 143]))}
    st.note_window(rx, stamps, taken_ns=170 * ms, idle_ns=160 * ms)  # a run until 160 ms
    est = pd.DataFrame({"tag": ["T1"], "seq": [7], "t_ns": [100 * ms]})
    st.note_fixes(est, run_ns=175 * ms, handed_ns=180 * ms, fix_ns=190 * ms,
                  published_ns=200 * ms)
    got = st.ms()
    # the last report (read at 130 ms) bounds the fix
    want = [30, 5, 3, 12, 10, 10, 5, 5, 10, 10]
    assert list(got) == list(STAGES) and sum(want) == 200 - 100
    assert [v.tolist() for v in got.values()] == [[w] for w in want]
    assert stages_line(got).endswith("last report -> published 70.0/70.0, max 70.0")
    st.note_fixes(est, 1, 2, 3, 4)  # a fix already traced, or never seen: not counted
    assert len(st.ms()["spread"]) == 1 and stages_line(FixStages().ms()) == ""


def test_the_feed_hands_on_each_rows_stamps_with_it_across_windows() -> None:
    feed = LiveFeed()
    ing = {g: GatewayIngest(g, g) for g in ("g1", "g2")}
    feed.put(ing["g1"].feed(50, LINE), (51, 52))
    feed.put(ing["g2"].feed(100, LINE), (101, 102))
    tables, _ = feed.window()  # g2's row waits for g1
    assert tables["rx"]["t_ns"].tolist() == [50]
    assert feed.stamps["put_ns"].tolist() == [51] and feed.stamps["sent_ns"].tolist() == [52]
    feed.put(Batch("g1", 120, {}))  # unstamped (put in process): sent = received
    tables, _ = feed.window()
    assert tables["rx"]["t_ns"].tolist() == [100]
    assert feed.stamps["put_ns"].tolist() == [101] and feed.stamps["recv_ns"][0] >= 102
    assert not len(feed.window()[0]["rx"]) and feed.stamps == {}


def test_every_fix_of_a_live_run_is_traced_and_its_stages_are_its_latency() -> None:
    survey = read_survey(LOG)
    assert survey is not None
    feed, pipe = LiveFeed(), LivePipeline(survey, ["tdoa-kf"], LiveOutputs([]))
    for tables, end in feed_windows(LOG, feed, 4.0):
        pipe.stages.note_window(tables["rx"], feed.stamps, 0, 0)
        pipe.push(tables["rx"], tables["tx"], tables["boot"], end)
    stages = pipe.stages.ms()
    assert pipe.published > 20 and len(stages["spread"]) == pipe.published
    total = sum(stages.values())
    # taken at 0 in this test: the sum is published - first report all the same
    np.testing.assert_allclose(total, pipe.latency_ms(), atol=1e-6)

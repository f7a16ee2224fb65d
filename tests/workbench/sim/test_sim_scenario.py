"""Scenario file: defaults, survey embedding, trajectories, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from simcheck import PAPER_SURVEY, paper_text

from workbench.model.errors import ScenarioError
from workbench.sim.radio_config import CLOCK_PRESETS
from workbench.sim.scenario import ProtocolKind, load_scenario, parse_scenario
from workbench.sim.trajectory import CircleTrajectory, StaticTrajectory, WaypointTrajectory

PERIODIC = 'kind = "tdoa-periodic"'


def test_defaults_follow_radio_md() -> None:
    sc = parse_scenario(paper_text(PERIODIC, radio=""))
    r = sc.radio
    assert (r.clock.h0, r.clock.h_1, r.clock.h_2) == CLOCK_PRESETS["tcxo"]
    assert r.timestamp_noise_ps == 150.0 and r.cfo_noise_ppm == 0.03
    assert r.ref_power_dbm == -77.0 and r.ref_distance_m == 5.0 and r.range_bias
    assert sc.protocol.kind is ProtocolKind.TDOA_PERIODIC and sc.protocol.sync_node == "S0"
    assert sc.protocol.sync_interval_ms == 100.0 and sc.protocol.reply_delay_us == 500.0
    assert sc.infrastructure == ["A1", "A2", "A3", "S0"]
    assert sc.survey.dimensions == 2 and sc.survey.node("A1").position_m == (5.2, 4.3, 0.0)


def test_ideal_zeroes_every_noise_default_but_explicit_keys_win() -> None:
    r = parse_scenario(paper_text(PERIODIC, radio="ideal = true\ntimestamp_noise_ps = 80")).radio
    assert (r.clock.h0, r.clock.h_1, r.clock.h_2) == (0.0, 0.0, 0.0)
    assert r.loss_prob == 0.0 and r.shadowing_db == 0.0 and r.ant_delay_spread_ticks == 0.0
    assert not r.range_bias and r.cfo_noise_ppm == 0.0
    assert r.timestamp_noise_ps == 80.0
    assert r.clock.offset_spread_ppm == 10.0  # crystal offsets are what is estimated, not noise


def test_survey_may_be_a_separate_file(tmp_path: Path) -> None:
    body = PAPER_SURVEY.replace("[survey]\n", "").replace("[[survey.node]]", "[[node]]")
    (tmp_path / "room.toml").write_text(body)
    text = (
        paper_text(PERIODIC)
        .replace(PAPER_SURVEY, "")
        .replace("duration_s", 'survey = "room.toml"\nduration_s')
    )
    (tmp_path / "sc.toml").write_text(text)
    assert load_scenario(tmp_path / "sc.toml").survey.anchors == ["A1", "A2", "A3"]


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("duration_s = 20.0", "", "duration_s is required"),
        ("seed = 7", "sed = 7", "sed is not a known key"),
        (
            "ideal = true",
            "ideal = true\ntimestamp_noise_ps = -1",
            "radio.timestamp_noise_ps must be >= 0",
        ),
        ("ideal = true", "ideal = true\nfoo = 1", "radio.foo is not a known key"),
        ("ideal = true", 'ideal = true\n[radio.clock]\npreset = "rubidium"', "radio.clock.preset"),
        (
            "ideal = true",
            "ideal = true\n[radio.clock.offsets_ppm]\nZ9 = 1.0",
            "radio.clock.offsets_ppm.Z9",
        ),
        (
            "ideal = true",
            "ideal = true\n[[radio.nlos]]\nmin_m = [1, 1, 0]\nmax_m = [0, 2, 1]",
            r"radio.nlos\[0\].max_m",
        ),
        (PERIODIC, 'kind = "tdoa-backward"', "protocol.kind must be one of"),
        (PERIODIC, PERIODIC + '\nsync_node = "A1"', "protocol.sync_node 'A1' is not a sync node"),
        (PERIODIC, PERIODIC + "\nsync_interval_ms = 0", "protocol.sync_interval_ms must be > 0"),
        (PERIODIC, PERIODIC + '\nanchors = ["A1", "Q7"]', "protocol.anchors"),
        (
            "position_m = [0.0, 2.0]\n",
            'trajectory = "waypoints"\npoints_m = [[0, 0], [1, 1]]\n',
            r"tag\[0\].speed_m_s is required",
        ),
        (
            "position_m = [0.0, 2.0]\n",
            'trajectory = "spiral"\n',
            r"tag\[0\].trajectory must be one of",
        ),
        (
            "position_m = [0.0, 2.0]\n",
            "position_m = [0.0]\n",
            r"tag\[0\].position_m must be a list",
        ),
        ('id = "T1"', 'id = "A1"', r"tag\[0\].id 'A1' is already used"),
        ('id = "T1"', 'id = "T1"\ncolour = "red"', r"tag\[0\].colour is not a known key"),
        ('id = "A3"', 'id = "A2"', "survey: .*duplicate id 'A2'"),
        ("dimensions = 2", "dimensions = 4", "survey: .*dimensions must be 2 or 3"),
    ],
)
def test_scenario_errors_name_the_key(old: str, new: str, match: str) -> None:
    text = paper_text(PERIODIC)
    assert old in text
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(text.replace(old, new, 1), "sc.toml")


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ('[[reboot]]\nnode = "B9"\nat_s = 3.0', r"reboot\[0\].node 'B9'"),
        ('[[reboot]]\nnode = "A1"\nat_s = 30.0', r"reboot\[0\].at_s must be <= 20"),
        ('[host]\nstart_utc = "yesterday"', "host.start_utc must be an ISO 8601 time"),
        ("[link]\nbogus = 1", "link: unknown key 'bogus'"),
        ("[link]\nlose_line_prob = 2.0", "link: lose_line_prob"),
        ("[link.gateway.T1]\nlose_line_prob = 0.1", "link.gateway.T1 'T1' is not a gateway"),
    ],
)
def test_errors_in_other_tables_name_the_key(extra: str, match: str) -> None:
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(paper_text(PERIODIC, extra=extra), "sc.toml")


def test_invalid_toml_and_missing_file_are_scenario_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        parse_scenario("seed = = 1")
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.toml")


def test_host_start_and_per_gateway_link_overrides() -> None:
    extra = (
        '[host]\nstart_utc = "2024-03-01T00:00:00.5Z"\n'
        "[link]\nlose_line_prob = 0.01\n[link.gateway.A2]\nlose_line_prob = 0.2\n"
    )
    sc = parse_scenario(paper_text(PERIODIC, extra=extra))
    assert sc.host.start_ns == 1709251200_500_000_000
    assert sc.link_table("A1") == {"lose_line_prob": 0.01}
    assert sc.link_table("A2") == {"lose_line_prob": 0.2}


def test_static_and_circle_trajectories() -> None:
    t = np.array([0.0, 2.5, 5.0, 10.0])
    assert np.array_equal(
        StaticTrajectory((1.0, 2.0, 3.0)).positions_m(t), np.tile([1.0, 2.0, 3.0], (4, 1))
    )
    c = CircleTrajectory((1.0, 1.0, 2.0), 2.0, 10.0).positions_m(t)
    assert np.allclose(np.linalg.norm(c[:, :2] - 1.0, axis=1), 2.0) and np.allclose(c[:, 2], 2.0)
    assert np.allclose(c[[0, 1, 2, 3]], [[3, 1, 2], [1, 3, 2], [-1, 1, 2], [3, 1, 2]])


def test_waypoints_move_at_the_speed_dwell_and_loop() -> None:
    wp = WaypointTrajectory(((0, 0, 0), (3, 4, 0)), speed_m_s=1.0, dwell_s=2.0)
    p = wp.positions_m(np.array([0.0, 2.0, 4.5, 7.0, 9.0, 100.0]))
    assert np.allclose(p, [[0, 0, 0], [0, 0, 0], [1.5, 2, 0], [3, 4, 0], [3, 4, 0], [3, 4, 0]])
    loop = WaypointTrajectory(((0, 0, 1), (2, 0, 1), (2, 2, 1)), speed_m_s=2.0, loop=True)
    period = (2 + 2 + np.hypot(2, 2)) / 2.0
    t = np.linspace(0, period, 7)
    assert np.allclose(loop.positions_m(t), loop.positions_m(t + 3 * period))
    steps = np.linalg.norm(np.diff(loop.positions_m(np.linspace(0, 0.9, 10)), axis=0), axis=1)
    assert np.allclose(steps, 0.2)  # 2 m/s on the first leg

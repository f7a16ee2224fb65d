"""Site survey loader: the PROTOCOL.md example loads, and every mistake names its key and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from workbench.model.errors import SurveyError
from workbench.model.events import Role
from workbench.model.survey import SurveyNode, load_survey, parse_survey

PAPER_ROOM = """\
version = 1
name = "paper-room"            # free text
frame = "room"                 # name of the coordinate frame, metres
dimensions = 2                 # 2 or 3: the solvers' space

[[node]]
id = "A1"
role = "anchor"                # anchor | sync | tag
position_m = [5.2, 4.3, 0.0]   # always three numbers; z ignored when dimensions = 2

[[node]]
id = "A2"
role = "anchor"
position_m = [0.0, 0.0, 0.0]

[[node]]
id = "A3"
role = "anchor"
position_m = [0.0, 4.3, 0.0]
range_bias_m = 0.12
range_scale = 0.98
antenna_delay_ticks = 16436

[[node]]
id = "S0"
role = "sync"
position_m = [2.0, 0.0, 0.0]
"""


def test_paper_room_survey_loads_with_roles_positions_and_calibration() -> None:
    survey = parse_survey(PAPER_ROOM)
    assert survey.name == "paper-room"
    assert survey.dimensions == 2
    assert survey.anchors == ["A1", "A2", "A3"]
    assert survey.sync_nodes == ["S0"]
    np.testing.assert_array_equal(survey.positions(["A1", "S0"]),
                                  [[5.2, 4.3, 0.0], [2.0, 0.0, 0.0]])
    a3 = survey.node("A3")
    assert (a3.range_bias_m, a3.range_scale, a3.antenna_delay_ticks) == (0.12, 0.98, 16436)
    assert survey.node("A1").role is Role.ANCHOR


def test_survey_round_trips_through_toml() -> None:
    survey = parse_survey(PAPER_ROOM)
    assert parse_survey(survey.to_toml()) == survey


def test_with_node_replaces_calibration_of_one_node() -> None:
    survey = parse_survey(PAPER_ROOM)
    a1 = survey.node("A1")
    updated = survey.with_node(SurveyNode(a1.id, a1.role, a1.position_m, range_bias_m=0.3))
    assert updated.node("A1").range_bias_m == 0.3
    assert updated.node("A2") == survey.node("A2")


def test_bounds_cover_infrastructure_with_margin() -> None:
    low, high = parse_survey(PAPER_ROOM).bounds_m(margin_m=0.5)
    np.testing.assert_allclose(low, [-0.5, -0.5, -0.5])
    np.testing.assert_allclose(high, [5.7, 4.8, 0.5])


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("frame = \"room\"", "frame = \"room\"\ncolour = 1"), r"<survey>:4: unknown key 'colour'"),
        (("range_scale = 0.98", "range_scale = 0.98\nheight_m = 2"),
         r":\d+: unknown key 'height_m'"),
        (("position_m = [0.0, 0.0, 0.0]\n", ""), r"is missing 'position_m'"),
        (("id = \"A3\"", "id = \"A2\""), r"duplicate id 'A2'"),
        (("position_m = [5.2, 4.3, 0.0]", "position_m = [5.2, 4.3]"),
         r":9: position_m of A1 must be three"),
        (("dimensions = 2", "dimensions = 4"), r":4: dimensions must be 2 or 3"),
        (("dimensions = 2", "dimensions = 3"), r"dimensions = 3 but every anchor has z = 0"),
        (("role = \"sync\"", "role = \"master\""), r"role 'master' of S0"),
        (("version = 1", "version = 2"), r":1: version must be 1"),
        (("range_scale = 0.98", "range_scale = -1.0"), r"range_scale must be > 0"),
        (("id = \"A1\"", "id = \"anchor-one-too-long\""), r"id 'anchor-one-too-long' must be 1-8"),
        (("position_m = [2.0, 0.0, 0.0]", "position_m = [2.0, \"x\", 0.0]"), r"finite number"),
    ],
)
def test_survey_error_names_the_key(edit: tuple[str, str], message: str) -> None:
    old, new = edit
    assert old in PAPER_ROOM
    with pytest.raises(SurveyError, match=message):
        parse_survey(PAPER_ROOM.replace(old, new, 1))


def test_survey_rejects_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SurveyError, match="not valid TOML"):
        parse_survey("version = = 1")
    with pytest.raises(SurveyError, match="does not exist"):
        load_survey(tmp_path / "nope.toml")
    with pytest.raises(SurveyError, match="cannot read survey file"):
        load_survey(tmp_path)


def test_unknown_node_lookup_names_the_node() -> None:
    with pytest.raises(SurveyError, match="node 'A9' is not in survey 'paper-room'"):
        parse_survey(PAPER_ROOM).node("A9")

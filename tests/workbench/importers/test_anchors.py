"""Anchor files: Bitcraze's YAML (block and flow style), the UTIL survey text and its .npz."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from tests.support import crazyflie_synth as cs
from workbench.importers.anchors import (
    parse_anchor_npz,
    parse_anchor_positions,
    parse_util_survey,
    read_anchors,
)
from workbench.model.errors import ImportFormatError


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_the_three_files_give_the_same_anchors(tmp_path: Path) -> None:
    pos = np.array([cs.ANCHORS_M[i] for i in range(8)])
    (tmp_path / "anchor_positions.yaml").write_text(cs.anchors_yaml())
    (tmp_path / "anchor_const1_survey.txt").write_text(cs.util_survey_text())
    (tmp_path / "anchor_const1.npz").write_bytes(_npz(an_pos=pos, an_quat=np.ones((8, 4))))
    got = [read_anchors(tmp_path / name) for name in
           ("anchor_positions.yaml", "anchor_const1_survey.txt", "anchor_const1.npz")]
    assert got[0] == got[1] == got[2] == cs.ANCHORS_M


def test_the_kind_is_told_by_content_not_by_name(tmp_path: Path) -> None:
    (tmp_path / "a").write_text(cs.util_survey_text())
    (tmp_path / "b").write_bytes(_npz(an_pos=np.zeros((3, 3))))
    (tmp_path / "c").write_text(cs.anchors_yaml())
    assert read_anchors(tmp_path / "a") == cs.ANCHORS_M
    assert read_anchors(tmp_path / "b") == {i: (0.0, 0.0, 0.0) for i in range(3)}
    assert read_anchors(tmp_path / "c") == cs.ANCHORS_M


def test_the_survey_text_takes_only_the_anN_p_lines() -> None:
    text = ("anchor0_1,1000.0,2000.0,3000.0\nanchorAnt0,9,9,9\nan0_quat,1,0,0,0\n"
            "an0_p,1.5,-2.25,0.125\n\nsome header\nan12_p, 3, 4, 5 ,\n")
    assert parse_util_survey(text, "s.txt") == {0: (1.5, -2.25, 0.125), 12: (3.0, 4.0, 5.0)}


@pytest.mark.parametrize(("text", "match"), [
    ("an0_p,1,2,3\nan0_p,1,2,3\n", r"s.txt:2: anchor id 0 is repeated"),
    ("an1_p,1,2\n", r"s.txt:1: an1_p needs x, y, z; got 2 fields"),
    ("an1_p,1,two,3\n", r"s.txt:1: an1_p y is not a number: 'two'"),
    ("an1_p,1,nan,3\n", r"s.txt:1: an1_p y is not finite"),
    ("anchor0_1,1,2,3\nan0_quat,1,0,0,0\n", r"s.txt: no anchor positions"),
    ("an300_p,1,2,3\n", r"anchor id 300 is repeated or above 255"),
])
def test_a_bad_survey_text_is_refused_naming_the_line(text: str, match: str) -> None:
    with pytest.raises(ImportFormatError, match=match):
        parse_util_survey(text, "s.txt")


def test_the_yaml_may_be_in_flow_style() -> None:
    text = "---\n0: {x: 1.5, y: -2, z: 0.25}\n'1': {z: 3, y: 2, x: 1}  # moved\n"
    assert parse_anchor_positions(text) == {0: (1.5, -2.0, 0.25), 1: (1.0, 2.0, 3.0)}


@pytest.mark.parametrize(("text", "match"), [
    ("0: {x: 1, y: 2}\n", "anchor 0 lacks z"),
    ("0: {x: 1, y: 2, z: 3}\n0:\n  x: 1\n", ":2: anchor id 0 is repeated"),
    ("0: {x: 1, x: 2, z: 3}\n", ":1: x is repeated"),
    ("0: {x: 1, w: 2, z: 3}\n", r":1: expected 'x: number' in \{...\}, got 'w: 2'"),
])
def test_a_bad_flow_yaml_is_refused(text: str, match: str) -> None:
    with pytest.raises(ImportFormatError, match=match):
        parse_anchor_positions(text, "a.yaml")


@pytest.mark.parametrize(("data", "match"), [
    (_npz(an_quat=np.zeros((2, 4))), "no 'an_pos' array"),
    (_npz(an_pos=np.zeros((4, 2))), r"an_pos must be \(N, 3\)"),
    (_npz(an_pos=np.full((2, 3), np.nan)), "an_pos must hold finite numbers"),
    (_npz(an_pos=np.zeros((2, 3)))[:40], "not a readable .npz file"),
    (b"PK\x03\x04garbage", "not a readable .npz file"),
])
def test_a_bad_npz_is_refused(data: bytes, match: str) -> None:
    with pytest.raises(ImportFormatError, match=f"c.npz: {match}"):
        parse_anchor_npz(data, "c.npz")


def test_a_missing_or_binary_anchor_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ImportFormatError, match="does not exist"):
        read_anchors(tmp_path / "none.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"0:\n  x: \xff\n")
    with pytest.raises(ImportFormatError, match="bin.yaml: not a text anchor file"):
        read_anchors(tmp_path / "bin.yaml")

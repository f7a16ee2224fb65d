"""Import the Labyrinth TWR dataset (Tim Pfeifer, TU Chemnitz, CC BY-SA 4.0) into a log.

The dataset enters at the measurement layer: ``range2`` lines of
``Indoor_UWB_Input.txt`` become the ranges table, ``point2`` lines of
``Indoor_UWB_GT.txt`` the truth table, and the anchor positions repeated on
every range line a 2-D survey. Dataset anchor ``105`` becomes anchor ``A105``;
the robot is tag ``T1``. The dataset's times are seconds from its start; a row's
``t_ns`` is ``t0_ns + round(t_s * 1e9)``. Odometry (``odom2diff``) has no table in
the log format and is skipped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from workbench.logformat.writer import LogWriter
from workbench.model.errors import ImportFormatError
from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode

log = logging.getLogger(__name__)

INPUT_FILE = "Indoor_UWB_Input.txt"
TRUTH_FILE = "Indoor_UWB_GT.txt"
TAG = "T1"
#: Two range lines of one anchor may disagree on its position by this much (print rounding).
_POSITION_TOL_M = 1e-6


@dataclass(frozen=True, slots=True)
class Labyrinth:
    """The dataset in the workbench's tables: ranges, truth and the survey."""

    ranges: pd.DataFrame
    truth: pd.DataFrame
    survey: Survey
    skipped_lines: int


def _floats(fields: list[str], where: str) -> list[float]:
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise ImportFormatError(f"{where}: expected numbers, got {' '.join(fields)!r}") from None
    if not all(np.isfinite(values)):
        raise ImportFormatError(f"{where}: non-finite number in {' '.join(fields)!r}")
    return values


def _read_lines(path: Path) -> list[list[str]]:
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise ImportFormatError(f"{path} does not exist; is this the labyrinth-twr folder?") \
            from None
    except (OSError, UnicodeDecodeError) as err:
        raise ImportFormatError(f"cannot read {path}: {err}") from err
    return [ln.split() for ln in text.splitlines()]


Anchors = dict[str, tuple[float, float]]


def _parse_ranges(path: Path, t0_ns: int) -> tuple[pd.DataFrame, Anchors, int]:
    rows: list[tuple[int, str, float, float]] = []
    anchors: Anchors = {}
    skipped = 0
    for no, f in enumerate(_read_lines(path), start=1):
        if not f or f[0] != "range2":
            skipped += bool(f)
            continue
        where = f"{path}:{no}"
        if len(f) < 7:
            raise ImportFormatError(
                f"{where}: range2 needs t, range, var, x, y, id; got {len(f) - 1} fields")
        t_s, r_m, var_m2, x_m, y_m = _floats(f[1:6], where)
        anchor = "A" + f[6]
        known = anchors.setdefault(anchor, (x_m, y_m))
        if max(abs(known[0] - x_m), abs(known[1] - y_m)) > _POSITION_TOL_M:
            raise ImportFormatError(f"{where}: anchor {f[6]} moved from {known} to {(x_m, y_m)}")
        rows.append((t0_ns + round(t_s * 1e9), anchor, r_m, var_m2))
    if not rows:
        raise ImportFormatError(f"{path}: no range2 lines")
    t, anchor_ids, r, v = zip(*rows)
    df = pd.DataFrame({"t_ns": np.array(t, dtype=np.int64), "tag": TAG, "anchor": list(anchor_ids),
                       "range_m": np.array(r), "var_m2": np.array(v)})
    return df, anchors, skipped


def _parse_truth(path: Path, t0_ns: int) -> tuple[pd.DataFrame, int]:
    rows, skipped = [], 0
    for no, f in enumerate(_read_lines(path), start=1):
        if not f or f[0] != "point2":
            skipped += bool(f)
            continue
        if len(f) < 4:
            raise ImportFormatError(f"{path}:{no}: point2 needs t, x, y; got {len(f) - 1} fields")
        t_s, x_m, y_m = _floats(f[1:4], f"{path}:{no}")
        rows.append((t0_ns + round(t_s * 1e9), x_m, y_m))
    if not rows:
        raise ImportFormatError(f"{path}: no point2 lines")
    arr = np.array(rows, dtype=np.float64)
    return pd.DataFrame({"t_ns": arr[:, 0].astype(np.int64), "tag": TAG, "x_m": arr[:, 1],
                         "y_m": arr[:, 2], "z_m": np.zeros(len(arr))}), skipped


def labyrinth_survey(anchors: Anchors) -> Survey:
    """Return the 2-D survey of the dataset's anchors (ids sorted)."""
    nodes = tuple(
        SurveyNode(a, Role.ANCHOR, (float(x), float(y), 0.0))
        for a, (x, y) in sorted(anchors.items())
    )
    return Survey(name="labyrinth-twr", frame="labyrinth", dimensions=2, nodes=nodes)


def read_labyrinth(folder: str | Path, *, t0_ns: int = 0) -> Labyrinth:
    """Return the dataset in ``folder`` (holding Indoor_UWB_Input.txt and Indoor_UWB_GT.txt)."""
    root = Path(folder)
    ranges, anchors, skipped_r = _parse_ranges(root / INPUT_FILE, t0_ns)
    truth, skipped_t = _parse_truth(root / TRUTH_FILE, t0_ns)
    return Labyrinth(ranges.sort_values("t_ns", kind="stable").reset_index(drop=True),
                     truth.sort_values("t_ns", kind="stable").reset_index(drop=True),
                     labyrinth_survey(anchors), skipped_r + skipped_t)


def import_labyrinth(folder: str | Path, out: str | Path, *, t0_ns: int = 0) -> Labyrinth:
    """Return the dataset after writing it to the log ``out`` (ranges, truth, survey attached)."""
    data = read_labyrinth(folder, t0_ns=t0_ns)
    with LogWriter(out, survey=data.survey, source=f"labyrinth-twr import of {folder}") as w:
        w.write_ranges(data.ranges)
        w.write_truth_table(data.truth)
    log.info("labyrinth: %d ranges, %d truth rows, %d other lines skipped", len(data.ranges),
             len(data.truth), data.skipped_lines)
    return data

"""The fix message: one JSON object per fix, built from rows of an estimates table.

The schema is documented in docs/recording.md ("Live output over MQTT"). The columns
read are those of an estimates table (``workbench.pipelines.output``, docs/methods.md).

The columns are turned into Python lists once per batch (numpy does the NaN -> null and
the covariance matrices); what is left per fix is building one dict and serialising it,
with orjson when it is installed (``uwb-workbench[bench]``), else the standard library.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from workbench.live.errors import FixTableError
from workbench.pipelines.output import (
    BASE_COLUMNS,
    COV_Z_COLUMNS,
    TAIL_COLUMNS,
    VELOCITY_COLUMNS,
)

try:  # orjson is optional: 2-5x faster per message than json.dumps (bench_live.py)
    import orjson
except ImportError:  # pragma: no cover - depends on the installed extras
    orjson = None  # type: ignore[assignment]

#: Columns every batch must have (the estimates table's base and tail columns); the z
#: covariance terms (3-D) and the velocity (tracks) are optional, all three or none.
REQUIRED_COLUMNS = BASE_COLUMNS + TAIL_COLUMNS

#: The keys of every message, in order; ``velocity_mps`` follows for track methods.
MESSAGE_KEYS = (
    "tag",
    "method",
    "t_ns",
    "t_s",
    "seq",
    "status",
    "position_m",
    "cov_m2",
    "n_anchors",
    "residual_rms_m",
)

# (row, col) of the covariance matrix -> column; the lower triangle mirrors the upper.
_COV_TERMS = {
    (0, 0): "cov_xx_m2",
    (0, 1): "cov_xy_m2",
    (1, 1): "cov_yy_m2",
    (0, 2): "cov_xz_m2",
    (1, 2): "cov_yz_m2",
    (2, 2): "cov_zz_m2",
}


class EncodedFix(NamedTuple):
    """One fix as sent: its tag and method (for the topic) and the JSON bytes."""

    tag: str
    method: str
    payload: bytes


def _check_columns(estimates: pd.DataFrame) -> None:
    """Return if ``estimates`` has the columns a message needs; else FixTableError."""
    have = set(estimates.columns)
    missing = [c for c in REQUIRED_COLUMNS if c not in have]
    for group in (COV_Z_COLUMNS, VELOCITY_COLUMNS):
        present = [c for c in group if c in have]
        if present and len(present) < len(group):
            missing += [c for c in group if c not in have]
    if missing:
        raise FixTableError(
            f"the fixes lack the estimates column(s) {', '.join(missing)}: pass rows of an "
            "estimates table (docs/methods.md, 'Estimates table')"
        )


def _strings(values: np.ndarray) -> list[str]:
    """Return a column of the table read as objects as a list of str (a missing category:
    "nan")."""
    return [str(v) for v in values.tolist()]


def _nullable(values: np.ndarray, nulls: bool) -> list[Any]:
    """Return ``values`` (any shape, float) as nested lists, NaN and inf as None if ``nulls``.

    Without ``nulls`` the floats stay as they are (orjson writes non-finite floats as null).
    """
    finite = np.isfinite(values)
    if not nulls or finite.all():
        return values.tolist()  # type: ignore[no-any-return]
    out = values.astype(object)
    out[~finite] = None
    return out.tolist()  # type: ignore[no-any-return]


def _floats(cols: dict[str, np.ndarray], n: int, names: tuple[str, ...]) -> np.ndarray:
    """Return the columns ``names`` as an (n, len(names)) float array, NaN for absent ones."""
    out = np.full((n, len(names)), np.nan)
    for j, name in enumerate(names):
        if name in cols:
            out[:, j] = cols[name].astype(float)
    return out


def _covariances(cols: dict[str, np.ndarray], n: int) -> np.ndarray:
    """Return the (n, 3, 3) covariance matrices in m^2, NaN where the table has no term."""
    terms = _floats(cols, n, tuple(_COV_TERMS.values()))
    cov = np.empty((n, 3, 3))
    for k, (i, j) in enumerate(_COV_TERMS):
        cov[:, i, j] = cov[:, j, i] = terms[:, k]
    return cov


def _table_columns(estimates: pd.DataFrame) -> dict[str, np.ndarray]:
    """Return every column of ``estimates`` as an object array (numbers as Python int and
    float, strings as str: exact).

    The whole table at once: taking a column from a DataFrame costs pandas 50-100 us, and a
    message needs 17 of them, which was most of the cost of a live run's few fixes.
    """
    values = estimates.to_numpy(dtype=object)
    return {str(name): values[:, i] for i, name in enumerate(estimates.columns)}


def _columns(estimates: pd.DataFrame, nulls: bool) -> dict[str, list[Any]]:
    """Return each message key's values for every row, as Python lists."""
    table, n = _table_columns(estimates), len(estimates)
    t_ns = table["t_ns"].astype(np.int64)
    cols: dict[str, list[Any]] = {
        "tag": _strings(table["tag"]),
        "method": _strings(table["method"]),
        "t_ns": t_ns.tolist(),
        "t_s": (t_ns / 1e9).tolist(),
        "seq": table["seq"].astype(np.int64).tolist(),
        "status": _strings(table["status"]),
        "position_m": _nullable(_floats(table, n, ("x_m", "y_m", "z_m")), nulls),
        "cov_m2": _nullable(_covariances(table, n), nulls),
        "n_anchors": table["n_anchors"].astype(np.int64).tolist(),
        "residual_rms_m": _nullable(table["residual_rms_m"].astype(float), nulls),
    }
    if VELOCITY_COLUMNS[0] in table:
        cols["velocity_mps"] = _nullable(_floats(table, n, VELOCITY_COLUMNS), nulls)
    return cols


def _messages(estimates: pd.DataFrame, nulls: bool) -> list[dict[str, Any]]:
    """Return one message dict per row (see ``fix_messages``)."""
    _check_columns(estimates)
    cols = _columns(estimates, nulls)
    keys = tuple(cols)
    return [dict(zip(keys, row)) for row in zip(*cols.values())]


def fix_messages(estimates: pd.DataFrame) -> list[dict[str, Any]]:
    """Return one message per row of ``estimates``: a dict with the keys of MESSAGE_KEYS.

    ``estimates``: rows of an estimates table (docs/methods.md). ``position_m`` is
    [x, y, z] and ``cov_m2`` the 3x3 covariance (both in the survey frame, m and m^2),
    with None for what the fix has not (z in 2-D, a rejected fix); track methods add
    ``velocity_mps`` [vx, vy, vz]. Raises FixTableError for missing columns.
    """
    return _messages(estimates, nulls=True)


def _dumps_json(message: dict[str, Any]) -> bytes:
    """Return ``message`` as compact JSON bytes (standard library)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def _encoder() -> tuple[Callable[[dict[str, Any]], bytes], bool]:
    """Return (dumps, whether NaN must be turned into None before it)."""
    if orjson is not None:
        return orjson.dumps, False
    return _dumps_json, True


def encode_fixes(estimates: pd.DataFrame) -> list[EncodedFix]:
    """Return each row of ``estimates`` as an EncodedFix: tag, method and the message's JSON.

    The JSON is ``fix_messages``' dict, UTF-8, compact, non-finite floats as null.
    Raises FixTableError for missing columns.
    """
    dumps, nulls = _encoder()
    return [EncodedFix(m["tag"], m["method"], dumps(m)) for m in _messages(estimates, nulls)]

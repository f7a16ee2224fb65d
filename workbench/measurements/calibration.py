"""Per-anchor TWR range calibration: the paper's linear regression of measured on true range.

The paper finds that ranges at a fixed distance d scatter around d + epsilon and
fits a line through measured against true range over several distances. Here,
per anchor,

    measured_m = range_bias_m + range_scale * true_m        (ordinary least squares)

and a calibrated range is ``(measured_m - range_bias_m) / range_scale`` (its
variance divided by range_scale^2). With the paper's numbers, epsilon = 0.847 m
and m = 0.96, a measured 5.647 m is a true 5.0 m.

True ranges come from a log's truth table (interpolated per tag at each range's
host time) or from a CSV of static stations ``t_from_s,t_to_s,x_m,y_m[,z_m]``:
the tag stood at (x, y, z) from t_from_s to t_to_s, seconds after the start of
the log. Distances are taken in the survey's dimensions, as the solvers take
them (2-D: in the plane).
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from workbench.model.errors import CalibrationError
from workbench.model.survey import Survey

log = logging.getLogger(__name__)

#: Fewer ranges than this per anchor give no fit.
MIN_RANGES = 3
#: True distances spread less than this fit the bias only (range_scale stays 1).
MIN_SPREAD_M = 0.2


@dataclass(frozen=True, slots=True)
class RangeFit:
    """One anchor's fit: bias (epsilon) and scale (m), residual spread, how much data."""

    anchor: str
    bias_m: float
    scale: float
    residual_std_m: float
    n: int
    true_min_m: float
    true_max_m: float
    slope_fitted: bool


def fit_line(true_m: np.ndarray, measured_m: np.ndarray, anchor: str = "") -> RangeFit:
    """Return the least-squares fit measured = bias + scale * true of paired arrays (n,)."""
    x = np.asarray(true_m, dtype=np.float64)
    y = np.asarray(measured_m, dtype=np.float64)
    if len(x) < MIN_RANGES:
        raise CalibrationError(
            f"anchor {anchor or '?'}: {len(x)} ranges with truth, at least {MIN_RANGES} needed"
        )
    slope = bool(np.ptp(x) >= MIN_SPREAD_M)
    if slope:
        scale, bias = np.polyfit(x, y, 1)
    else:
        scale, bias = 1.0, float(np.mean(y - x))
    res = y - (bias + scale * x)
    dof = max(len(x) - (2 if slope else 1), 1)
    if scale <= 0:
        raise CalibrationError(f"anchor {anchor}: fitted range_scale {scale:.3f} is not positive")
    return RangeFit(anchor, float(bias), float(scale), float(np.sqrt(res @ res / dof)), len(x),
                    float(x.min()), float(x.max()), slope)


def read_stations(path: str | Path) -> pd.DataFrame:
    """Return a stations CSV as columns t_from_s, t_to_s, x_m, y_m, z_m (z 0 when absent)."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as err:
        raise CalibrationError(f"cannot read stations file {p}: {err.strerror}") from err
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if rows and not _is_number(rows[0][0]):
        rows = rows[1:]
    out = []
    for line, r in enumerate(rows, start=2):
        if len(r) not in (4, 5) or not all(_is_number(c) for c in r):
            raise CalibrationError(f"{p}: row {line} must be t_from_s,t_to_s,x_m,y_m[,z_m]: {r}")
        v = [float(c) for c in r] + ([0.0] if len(r) == 4 else [])
        if not v[0] < v[1]:
            raise CalibrationError(f"{p}: row {line}: t_from_s must be below t_to_s")
        out.append(v)
    if not out:
        raise CalibrationError(f"{p}: no stations")
    return pd.DataFrame(out, columns=["t_from_s", "t_to_s", "x_m", "y_m", "z_m"])


def _is_number(text: str) -> bool:
    try:
        return np.isfinite(float(text))
    except ValueError:
        return False


def positions_from_stations(t_ns: np.ndarray, stations: pd.DataFrame, t0_ns: int) -> np.ndarray:
    """Return tag positions (n, 3) at host times (n,); NaN outside every station's interval."""
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(t0_ns)) * 1e-9
    lo = stations["t_from_s"].to_numpy()
    hi = stations["t_to_s"].to_numpy()
    order = np.argsort(lo)
    if np.any(lo[order][1:] < hi[order][:-1]):
        raise CalibrationError("stations overlap in time; each instant holds one position")
    k = np.searchsorted(lo[order], t_s, side="right") - 1
    inside = (k >= 0) & (t_s <= hi[order][np.maximum(k, 0)])
    xyz = stations[["x_m", "y_m", "z_m"]].to_numpy()[order]
    return np.where(inside[:, None], xyz[np.maximum(k, 0)], np.nan)


def positions_from_truth(t_ns: np.ndarray, tag: np.ndarray, truth: pd.DataFrame) -> np.ndarray:
    """Return truth positions (n, 3) interpolated per tag at host times; NaN outside its span."""
    t = np.asarray(t_ns, dtype=np.int64)
    tags = np.asarray(tag, dtype=object).astype(str)
    out = np.full((len(t), 3), np.nan)
    ttags = truth["tag"].astype(str).to_numpy()
    for name in np.unique(tags):
        tr = truth[ttags == name].sort_values("t_ns")
        rows = tags == name
        if len(tr) == 0:
            continue
        tt = tr["t_ns"].to_numpy(np.int64)
        inside = (t[rows] >= tt[0]) & (t[rows] <= tt[-1])
        cols = [np.interp(t[rows], tt, tr[c].to_numpy(np.float64)) for c in ("x_m", "y_m", "z_m")]
        out[rows] = np.where(inside[:, None], np.column_stack(cols), np.nan)
    return out


def true_ranges_m(ranges: pd.DataFrame, positions_m: np.ndarray, survey: Survey) -> np.ndarray:
    """Return the true range (n,) of each row: |position - anchor| in the survey's dimensions."""
    anchors = ranges["anchor"].astype(str).to_numpy()
    unknown = sorted(set(anchors) - set(survey.anchors))
    if unknown:
        raise CalibrationError(f"ranges from anchor(s) {', '.join(unknown)} not in the survey")
    ids = sorted(set(anchors))
    pos = survey.positions(ids)
    a = pos[np.searchsorted(ids, anchors)] if len(anchors) else np.zeros((0, 3))
    d = survey.dimensions
    return np.linalg.norm(positions_m[:, :d] - a[:, :d], axis=1)


def fit_calibration(ranges: pd.DataFrame, true_m: np.ndarray) -> dict[str, RangeFit]:
    """Return the fit of every anchor with enough ranges that have a true range."""
    meas = ranges["range_m"].to_numpy(np.float64)
    names = ranges["anchor"].astype(str).to_numpy()
    good = np.isfinite(meas) & np.isfinite(true_m)
    fits: dict[str, RangeFit] = {}
    for anchor in sorted(set(names[good])):
        m = good & (names == anchor)
        if m.sum() < MIN_RANGES:
            log.warning("calibration: anchor %s has %d ranges with truth; not fitted",
                        anchor, m.sum())
            continue
        fits[anchor] = fit_line(true_m[m], meas[m], anchor)
    if not fits:
        raise CalibrationError("no anchor has ranges with a true range to fit")
    return fits


def distance_summary(
    ranges: pd.DataFrame, true_m: np.ndarray, *, bin_m: float = 0.25
) -> pd.DataFrame:
    """Return per anchor and true distance (binned to ``bin_m``) a box-plot summary of the error.

    Columns: anchor, true_m (bin centre), n, min_m, q1_m, median_m, q3_m, max_m, all of
    measured - true.
    """
    err = ranges["range_m"].to_numpy(np.float64) - true_m
    good = np.isfinite(err)
    df = pd.DataFrame({
        "anchor": ranges["anchor"].astype(str).to_numpy()[good],
        "true_m": np.round(true_m[good] / bin_m) * bin_m,
        "err": err[good],
    })
    g = df.groupby(["anchor", "true_m"], sort=True)["err"]
    out = g.agg(n="size", min_m="min", max_m="max", median_m="median")
    out["q1_m"] = g.quantile(0.25)
    out["q3_m"] = g.quantile(0.75)
    cols = ["anchor", "true_m", "n", "min_m", "q1_m", "median_m", "q3_m", "max_m"]
    return out.reset_index()[cols]


def calibrated_survey(survey: Survey, fits: dict[str, RangeFit]) -> Survey:
    """Return ``survey`` with range_bias_m and range_scale of each fitted anchor replaced."""
    out = survey
    for anchor, fit in fits.items():
        node = replace(survey.node(anchor), range_bias_m=fit.bias_m, range_scale=fit.scale)
        out = out.with_node(node)
    return out


def correct_ranges(ranges: pd.DataFrame, survey: Survey) -> pd.DataFrame:
    """Return ``ranges`` with each anchor's calibration: (r - bias) / scale, var / scale^2."""
    names = ranges["anchor"].astype(str).to_numpy()
    bias = np.zeros(len(names))
    scale = np.ones(len(names))
    for anchor in set(names):
        if survey.has(anchor):
            node = survey.node(anchor)
            m = names == anchor
            bias[m], scale[m] = node.range_bias_m, node.range_scale
    out = ranges.copy()
    out["range_m"] = (ranges["range_m"].to_numpy(np.float64) - bias) / scale
    out["var_m2"] = ranges["var_m2"].to_numpy(np.float64) / scale**2
    return out

"""The Allan-deviation plot of the recording: per anchor, the measured points and the fitted model.

The plot is a static 2-D view with log10(tau / s) across and log10(Allan deviation) up (y is
flipped as on the floor plan): per clock column, points for the measured deviation of its
offsets (anchor against the sync node), a line for the fitted model of the pair, and a
thinner one for the anchor's own oscillator alone (the sync node's common part removed),
which is what its Kalman clock uses (workbench/clocks/identify.py).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pandas as pd
import rerun as rr

from workbench.model.errors import WorkbenchError
from workbench.viewer import blueprint as bp
from workbench.viewer.columns import Item

log = logging.getLogger(__name__)

ROOT = "/clocks/allan"


def allan_frame(log_: Any, survey: Any) -> pd.DataFrame:
    """Return the identified Allan points of a radio log (empty when it has no usable SYNCs)."""
    from workbench.pipelines.clock_noise import noise_report

    rx, tx = getattr(log_, "rx", None), getattr(log_, "tx", None)
    if rx is None or tx is None or not len(rx) or survey is None:
        return pd.DataFrame()
    try:
        return noise_report(rx, tx, survey, boot=getattr(log_, "boot", None)).allan
    except WorkbenchError as err:
        log.info("no Allan plot: %s", err)
        return pd.DataFrame()


def _xy(tau: np.ndarray, adev: np.ndarray) -> np.ndarray:
    """Return plot coordinates (n, 2): log10 tau across, -log10 adev (y flipped) down."""
    return np.column_stack([np.log10(tau), -np.log10(adev)])


def allan_items(allan: pd.DataFrame) -> list[Item]:
    """Return one item per clock column (measured points, pair model, own model)."""
    if not len(allan):
        return []
    items = []
    for i, ((seg, col), rows) in enumerate(allan.groupby(["segment", "column"], sort=True)):
        anchor = str(rows["anchor"].iloc[0])
        ok = np.isfinite(rows["adev"]) & (rows["adev"] > 0) & (rows["adev_model"] > 0)
        if not ok.any():
            continue
        r = rows[ok]
        tau = r["tau_s"].to_numpy(float)
        rgb = bp.ANCHOR_RGB[i % len(bp.ANCHOR_RGB)]
        path = f"{ROOT}/{bp.part(anchor)}/seg{seg}_col{col}"
        meas = _xy(tau, r["adev"].to_numpy(float))
        model = _xy(tau, r["adev_model"].to_numpy(float))
        own_v = r["adev_own"].to_numpy(float)
        own = _xy(tau[own_v > 0], own_v[own_v > 0])
        items.append(Item(path, bp.ALLAN, _sender(path, anchor, meas, model, own, rgb)))
    return items


def _sender(
    path: str,
    anchor: str,
    meas: np.ndarray,
    model: np.ndarray,
    own: np.ndarray,
    rgb: tuple[int, int, int],
) -> Any:
    def run(rec: rr.RecordingStream) -> None:
        colour = bp.color(rgb)
        rec.log(f"{path}/measured", rr.Points2D(meas, colors=colour, radii=0.02,
                                                labels=[anchor] + [""] * (len(meas) - 1)),
                static=True)
        rec.log(f"{path}/model", rr.LineStrips2D([model], colors=colour, radii=0.008),
                static=True)
        if len(own) > 1:
            rec.log(f"{path}/own", rr.LineStrips2D([own], colors=bp.color(rgb, 128),
                                                   radii=0.004), static=True)

    return run

"""The Allan plot: one item per clock column in the Allan panel, points and model in log-log."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from workbench.clocks.identify import identify_clocks
from workbench.viewer import blueprint as bp
from workbench.viewer.allan import allan_items

sys.path.insert(0, str(Path(__file__).parents[1] / "clocks"))
from test_identify import TCXO, _syncs  # noqa: E402


def test_each_clock_column_gets_one_allan_item_in_its_panel() -> None:
    ident = identify_clocks(_syncs(8, [TCXO] * 3, n_sync=600))
    allan = ident.allan.assign(segment=0)
    items = allan_items(allan)
    assert [i.panel for i in items] == [bp.ALLAN] * 3
    assert len({i.path for i in items}) == 3
    # measured and modelled deviations agree on average in log space (the fit is unbiased)
    ratio = np.log(allan["adev"] / allan["adev_model"])
    assert abs(ratio.mean()) < 0.15


def test_no_allan_points_no_items() -> None:
    assert allan_items(pd.DataFrame()) == []

"""Reception corrections applied before the clock models.

The DW1000's first-path timestamp depends on received power: a strong signal is
stamped early, a weak one late (Decawave APS011). RADIO.md's table at 64 MHz PRF:
+8.1 cm at -93 dBm, 0 at -77 dBm, -11.0 cm at -61 dBm, roughly linear between;
outside it the end values hold. Subtracting it from every reception (SYNC and RANGE
alike) removes the bias between an anchor's SYNC path and its RANGE path, which the
clock offset cannot absorb when the two arrive at different powers.
"""

from __future__ import annotations

import numpy as np

from workbench.model.constants import TICK_M

#: APS011 range bias versus received power (dBm -> metres), RADIO.md.
BIAS_RXP_DBM = np.array([-93.0, -77.0, -61.0])
BIAS_M = np.array([0.081, 0.0, -0.110])


def power_bias_m(rxp_dbm: np.ndarray) -> np.ndarray:
    """Return the range bias (n,) metres of receptions at ``rxp_dbm`` (0 without a power)."""
    rxp = np.asarray(rxp_dbm, dtype=float)
    bias = np.interp(rxp, BIAS_RXP_DBM, BIAS_M)
    return np.where(np.isfinite(rxp), bias, 0.0)


def power_bias_ticks(rxp_dbm: np.ndarray) -> np.ndarray:
    """Return the correction (n,) ticks to add to RX timestamps: minus the bias in time."""
    return -power_bias_m(rxp_dbm) / TICK_M

"""The bundled DS-TWR sample (simulator truth): calibration, then fixes consistent with
their noise."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.paths import SAMPLES
from workbench.calibration.cli import calibrate
from workbench.logformat.reader import read_log
from workbench.pipelines.twr import run_twr
from workbench.pipelines.twr_params import TwrParams, TwrSolver
from workbench.replay.run import truth_at

SAMPLE = SAMPLES / "paper-twr-calibration.mcap"
WINDOW_MS = 350.0  # one round over the three anchors takes 300 ms at 10 exchanges/s


@pytest.fixture(scope="module")
def sample():
    log_ = read_log(SAMPLE)
    return log_, calibrate(log_, log_.survey)


def _static_fixes(log_, out) -> tuple[np.ndarray, np.ndarray]:
    """Return (ok fixes with all three ranges while the tag stood still, truth there)."""
    now = truth_at(log_.truth, out.t_ns, out.tag)
    before = truth_at(log_.truth, out.t_ns - int(WINDOW_MS * 1e6), out.tag)
    still = np.linalg.norm(now - before, axis=1) < 1e-3
    sel = out.fixes.ok & still & (out.fixes.n_meas == 3)
    return sel, now


def test_calibration_of_the_sample_leaves_timestamp_noise(sample) -> None:
    _, result = sample
    # The sample's radio: 150 ps per RX timestamp, TX times exact: a DS-TWR range sd of
    # 0.612 * 150 ps * c = 2.75 cm. A linear fit cannot absorb the power-dependent bias
    # (linear in dBm, so in log distance) entirely; allow 30 % above the timestamp noise.
    for fit in result.fits.values():
        assert 0.0275 * 0.9 < fit.residual_std_m < 0.0275 * 1.3, fit


def test_calibrated_least_squares_fixes_match_their_covariance(sample) -> None:
    log_, result = sample
    sigma_m = float(np.sqrt(np.mean([f.residual_std_m**2 for f in result.fits.values()])))
    params = TwrParams(solver=TwrSolver.BATCHED, window_ms=WINDOW_MS, sigma_m=sigma_m)
    out = run_twr(log_, params, result.survey)
    sel, truth = _static_fixes(log_, out)
    assert sel.sum() > 2000
    e = out.fixes.xyz_m[sel, :2] - truth[sel, :2]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(out.fixes.cov_m2[sel, :2, :2]), e)
    # A consistent 2-D estimator has mean NEES 2. What calibration leaves per station (about
    # 1 cm against a 3.6 cm sd) adds up to (1 / 3.6)^2 = 0.08 per axis; the five stations'
    # errors are correlated, so the mean is no better than a few independent samples.
    assert 1.5 < nees.mean() < 2.6
    uncalibrated = run_twr(log_, params, log_.survey)
    sel_u, _ = _static_fixes(log_, uncalibrated)
    e_u = uncalibrated.fixes.xyz_m[sel_u, :2] - truth[sel_u, :2]
    assert np.sqrt(np.mean(np.sum(e_u**2, 1))) > 2 * np.sqrt(np.mean(np.sum(e**2, 1)))

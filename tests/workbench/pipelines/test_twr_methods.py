"""TWR methods end to end: rx/tx (or ranges) -> calibration -> epochs -> fixes, and bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.twr_synth import TwrWorld, as_log, generate, static, survey_of, write_log
from workbench.epochs.exchanges import assemble_exchanges, exchange_ranges
from workbench.logformat.reader import read_log
from workbench.logformat.tables import empty_table
from workbench.measurements.calibration import calibrated_survey, fit_line
from workbench.model.errors import MethodError
from workbench.pipelines.catalog import SUMMARIES
from workbench.pipelines.twr import run_twr, twr_methods
from workbench.pipelines.twr_params import TwrParams, TwrSolver, apply_twr_overrides
from workbench.replay.run import estimates_frame

ROOM = {"A1": (5.2, 4.3, 0.0), "A2": (0.0, 0.0, 0.0), "A3": (0.0, 4.3, 0.0)}
TAG_XY = (2.0, 2.0)
# 150 ps per RX timestamp gives a DS-TWR range sd of 0.612 * 150 ps * c = 2.75 cm (see the
# calibration tests); the methods are told so.
SIGMA_TS_S, SIGMA_M = 150e-12, 0.0275
SPECS = {s.name: s for s in twr_methods()}
NEES_MAX = 30.0  # chi-square(2) beyond 30: probability 3e-7


def _world(**kw) -> TwrWorld:
    return TwrWorld(anchors=ROOM, sigma_ts_s=SIGMA_TS_S, period_s=0.1, gap_s=0.004,
                    skew_ppm={"T1": 6.0, "A1": -12.0, "A2": 9.0, "A3": 2.0}, **kw)


def _params(name: str, **kw) -> TwrParams:
    # A window shorter than the 100 ms round: each fix holds one round's ranges.
    return replace(SPECS[name].params, sigma_m=SIGMA_M, window_ms=60.0, **kw)


def _nees(out, xy: tuple[float, float]) -> np.ndarray:
    ok = out.fixes.ok
    e = out.fixes.xyz_m[ok, :2] - np.array(xy)
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(out.fixes.cov_m2[ok, :2, :2]), e)


def test_registry_names_the_seven_methods() -> None:
    assert list(SPECS) == ["twr-closed", "twr-powell", "twr-bfgs", "twr-lsq", "twr-ekf",
                           "twr-smooth", "twr-meas"]
    assert all(SUMMARIES[s.name] for s in SPECS.values())
    assert SPECS["twr-meas"].layer == "ranges"


@pytest.mark.parametrize("name", ["twr-closed", "twr-powell", "twr-bfgs", "twr-lsq"])
def test_solver_methods_fix_a_static_tag_within_its_covariance(name: str) -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=60, seed=4)
    out = run_twr(as_log(tables, survey_of(world)), _params(name), survey_of(world))
    # Per round: the first range (A1) opens a one-anchor epoch (no fix), the second (A2) a
    # two-anchor one, the third a full fix.
    full = out.fixes.n_meas == 3
    assert full.sum() == 60 and out.fixes.ok[full].all()
    two = out.fixes.status[out.fixes.n_meas == 2]
    if name == "twr-closed":
        assert set(two) == {"too_few_measurements"}
    else:
        # A1-A2 is the room's diagonal and the tag is 0.27 m off it: noise often leaves the
        # circles apart (a fix on the line, singular), and the first has no history yet.
        assert set(two) <= {"ok", "singular_geometry", "ambiguous_mirror", "no_convergence"}
        assert (two == "ok").mean() > 0.6
    assert (_nees(out, TAG_XY) < NEES_MAX).all()
    assert out.counts["exchanges"] == 180 and out.counts["epochs"] == 180
    assert set(out.measurements.columns) == {"fix", "anchor", "range_m", "sigma_m", "gated",
                                             "residual_m"}


def test_ekf_method_tracks_a_static_tag() -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=60, seed=5)
    out = run_twr(as_log(tables, survey_of(world)), _params("twr-ekf"), survey_of(world))
    ok = out.fixes.ok
    assert ok.sum() >= 175 and (out.fixes.n_meas[ok] == 1).all()
    # One round's fix has sd sigma sqrt(trace((J^T J)^-1)); the filter fuses every round,
    # so after 2 s (20 rounds) its error must be below that bound.
    u = np.array(TAG_XY) - np.array([v[:2] for v in ROOM.values()])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    one_round_m = SIGMA_M * np.sqrt(np.trace(np.linalg.inv(u.T @ u)))
    late = ok & (out.t_ns > out.t_ns[0] + 2_000_000_000)
    err = np.linalg.norm(out.fixes.xyz_m[late, :2] - np.array(TAG_XY), axis=1)
    assert np.sqrt(np.mean(err**2)) < one_round_m


def test_two_anchor_rows_of_the_paper_resolved_by_the_room_box() -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=40, seed=6)
    params = _params("twr-powell", anchors=("A2", "A3"))
    out = run_twr(as_log(tables, survey_of(world)), params, survey_of(world))
    assert (out.fixes.n_meas[out.fixes.ok] == 2).all() and out.fixes.ok.sum() >= 39
    assert (_nees(out, TAG_XY) < NEES_MAX).all()  # the mirror at x = -2 is outside the box


def test_ranges_table_methods_and_calibration_from_the_survey() -> None:
    world = _world(bias_m={"A1": 0.3, "A2": 0.3, "A3": 0.3})
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=60, seed=7)
    raw = run_twr(as_log(tables, survey_of(world)), _params("twr-lsq"), survey_of(world))
    ranges = raw.measurements
    # Fit each anchor's bias (one distance: bias only) and replay with the calibrated survey.
    fits = {}
    for a in ROOM:
        r = ranges.loc[ranges["anchor"] == a, "range_m"].to_numpy()
        true = np.hypot(*(np.array(TAG_XY) - ROOM[a][:2]))
        fits[a] = fit_line(np.full(len(r), true), r, a)
    cal = calibrated_survey(survey_of(world), fits)
    fixed = run_twr(as_log(tables, cal), _params("twr-lsq"), cal)
    assert (_nees(fixed, TAG_XY) < NEES_MAX).all()
    assert np.median(_nees(raw, TAG_XY)) > 50  # a 0.3 m bias is 7 sigma: uncalibrated is off
    # A log that holds ranges only enters at the measurement layer (twr-meas).
    table = exchange_ranges(assemble_exchanges(tables.rx, tables.tx), sigma_m=SIGMA_M)
    only = as_log(replace(tables, rx=empty_table("rx"), tx=empty_table("tx")), cal,
                  ranges=table.drop(columns=["seq"]))
    meas = run_twr(only, replace(_params("twr-meas"), calibrate=True), cal)
    assert meas.fixes.ok.sum() >= 60 and (_nees(meas, TAG_XY) < NEES_MAX).all()


def test_replay_builds_the_estimates_table_from_the_output() -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=10, seed=8)
    out = run_twr(as_log(tables, survey_of(world)), _params("twr-lsq"), survey_of(world))
    est = estimates_frame(out, "twr-lsq", tables.truth)
    assert len(est) == 30 and {"err_m", "seq", "n_anchors"} <= set(est.columns)
    ok = est["status"] == "ok"
    np.testing.assert_allclose(est.loc[ok, "err_m"], np.hypot(est.loc[ok, "x_m"] - TAG_XY[0],
                                                               est.loc[ok, "y_m"] - TAG_XY[1]))
    assert (est["seq"] == np.arange(30) % 256).all()


def test_a_real_log_file_round_trip(tmp_path: Path) -> None:
    world = _world()
    path = tmp_path / "twr.mcap"
    write_log(path, generate(world, static((*TAG_XY, 0.0)), n_rounds=20, seed=9), survey_of(world))
    log_ = read_log(path)
    out = run_twr(log_, _params("twr-closed"), log_.survey)
    assert out.fixes.ok.sum() == 20 and (_nees(out, TAG_XY) < NEES_MAX).all()


def test_log_without_exchanges_or_ranges_is_refused() -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=2, seed=1)
    empty = as_log(replace(tables, rx=empty_table("rx"), tx=empty_table("tx")), survey_of(world))
    with pytest.raises(MethodError, match="neither DS-TWR exchanges .* nor a ranges table"):
        run_twr(empty, _params("twr-lsq"), survey_of(world))
    with pytest.raises(MethodError, match="no DS-TWR exchanges"):
        run_twr(empty, _params("twr-lsq", source="exchanges"), survey_of(world))


def test_anchor_missing_from_the_survey_and_too_few_anchors_are_refused() -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=2, seed=1)
    log_ = as_log(tables, survey_of(world))
    partial = survey_of(replace(world, anchors={k: ROOM[k] for k in ("A1", "A2")}))
    with pytest.raises(MethodError, match="anchor.*A3 not in the survey"):
        run_twr(log_, _params("twr-lsq"), partial)
    with pytest.raises(MethodError, match="1 anchor.*cannot fix a tag in 2-D"):
        run_twr(log_, _params("twr-lsq", anchors=("A1",)), survey_of(world))
    with pytest.raises(MethodError, match="twr.anchors A7 are not anchors"):
        run_twr(log_, _params("twr-lsq", anchors=("A1", "A7")), survey_of(world))
    with pytest.raises(MethodError, match="no ranges of tag 'T9'"):
        run_twr(log_, _params("twr-lsq"), survey_of(world), tag="T9")


def test_nan_ranges_in_a_ranges_table_are_dropped_and_counted() -> None:
    world = _world()
    tables = generate(world, static((*TAG_XY, 0.0)), n_rounds=1, seed=1)
    ranges = pd.DataFrame({"t_ns": [1, 2, 3, 4], "tag": "T1", "anchor": ["A1", "A2", "A3", "A1"],
                           "range_m": [3.8, np.nan, 2.8, 3.8], "var_m2": 0.01})
    log_ = as_log(replace(tables, rx=empty_table("rx"), tx=empty_table("tx")), survey_of(world),
                  ranges=ranges)
    out = run_twr(log_, _params("twr-meas", history=False), survey_of(world))
    assert out.counts["ranges_dropped"] == 1 and len(out.t_ns) == 3


@pytest.mark.parametrize(("table", "message"), [
    ({"windw_ms": 3.0}, r"unknown key twr.'windw_ms'; \[twr\] keys are"),
    ({"window_ms": -1.0}, "twr.window_ms must be positive"),
    ({"solver": "newton"}, "twr.solver = 'newton': choose one of closed, powell"),
    ({"anchors": "A1"}, "expected a list of anchor ids"),
    ({"bounds": [[0, 0, 0], [1, -1, 1]]}, "low < high"),
    ({"bounds": "room"}, "choose survey, none"),
    ({"calibrate": 1}, "expected true or false"),
])
def test_bad_variant_keys_name_the_key(table: dict, message: str) -> None:
    with pytest.raises(MethodError, match=message):
        apply_twr_overrides(TwrParams(), table, "v.toml")


def test_variant_table_sets_every_kind_of_value() -> None:
    p = apply_twr_overrides(TwrParams(), {"solver": "ekf", "anchors": ["A1", "A2"],
                                          "bounds": [[0, 0, -1], [5, 4, 1]], "reset_after": 3,
                                          "window_ms": 250, "start_m": [1, 2]}, "v.toml")
    assert p.solver is TwrSolver.EKF and p.anchors == ("A1", "A2") and p.bounds == "box"
    assert p.box_m == (0, 0, -1, 5, 4, 1) and p.reset_after == 3 and p.window_ms == 250.0

"""Table II: bounds derived from the configured noise, rows from replays, the command."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from analyses.table2.table import (
    PAPER,
    Experiment,
    Table2Error,
    causal_sigma_m,
    experiment_of,
    format_table,
    table2,
)
from tests.support.paths import SAMPLES
from workbench.cli.table2 import main
from workbench.clocks.base import ClockParams
from workbench.model.constants import C_AIR_M_S, TICK_S
from workbench.replay.run import replay


def test_causal_sigma_is_the_range_stamp_alone_for_ideal_clocks() -> None:
    exp = Experiment(100.0, 99.0, 150.0)
    sigma = causal_sigma_m(exp, ClockParams(h0=0.0, hm2=0.0))
    assert sigma == pytest.approx(150e-12 * C_AIR_M_S, rel=1e-9)


def test_causal_sigma_for_white_fm_matches_the_random_walk_closed_form() -> None:
    # h-2 = 0: the skew becomes known exactly and the offset is a random walk (q1 dt per step)
    # seen through one RX stamp (R): P- = Q/2 + sqrt(Q^2/4 + Q R), P+ = P- R / (P- + R); the
    # RANGE adds q1 * delay and its own stamp R.
    exp = Experiment(500.0, 499.0, 150.0)
    h0 = 2e-19
    r = (150e-12) ** 2
    q = h0 / 2 * 0.5
    prior = q / 2 + math.sqrt(q * q / 4 + q * r)
    post = prior * r / (prior + r)
    expect = math.sqrt(post + h0 / 2 * 0.499 + r) * C_AIR_M_S
    assert causal_sigma_m(exp, ClockParams(h0=h0, hm2=0.0)) == pytest.approx(expect, rel=1e-9)


def test_experiment_comes_from_the_scenario() -> None:
    text = (
        "[protocol]\nkind = 'tdoa-periodic'\nsync_interval_ms = 300\nrange_delay_ms = 299\n"
        "[radio]\ntimestamp_noise_ps = 120\n"
    )
    assert experiment_of(text, "x") == Experiment(300.0, 299.0, 120.0)
    with pytest.raises(Table2Error, match="is not periodic TDoA"):
        experiment_of("[protocol]\nkind = 'twr'\n", "x")
    with pytest.raises(Table2Error, match="no scenario"):
        experiment_of(None, "x")
    with pytest.raises(Table2Error, match="does not describe the experiment"):
        experiment_of("[protocol]\nkind = 'tdoa-periodic'\n", "x")


def test_table_rows_are_the_replays_with_the_papers_numbers_beside() -> None:
    df = table2(SAMPLES, ["tdoa-kf", "tdoa-rts"], fast=True)
    assert list(df["method"]) == ["tdoa-kf"] * 3 + ["tdoa-rts"] * 3
    assert list(df["sync_ms"]) == [100, 300, 500] * 2
    kf = df[df["method"] == "tdoa-kf"]
    assert list(zip(kf["paper_20cm"], kf["paper_10cm"])) == [
        PAPER[("With filter", s)] for s in (100, 300, 500)
    ]
    assert df.loc[df["method"] == "tdoa-rts", "paper_row"].eq("").all()
    from workbench.logformat.reader import read_log

    lg = read_log(SAMPLES / "paper-tdoa-300ms.mcap")
    est = replay(lg, "tdoa-kf").estimates
    row = kf[kf["sync_ms"] == 300].iloc[0]
    ok = est["status"] == "ok"
    assert row["frames"] == len(est) and row["fixes"] == ok.sum()
    assert row["within_20cm"] == pytest.approx(100 * (est["err_m"][ok] <= 0.2).sum() / len(est))
    assert row["rmse_m"] == pytest.approx(np.sqrt(np.mean(est["err_m"][ok] ** 2)))
    # the perfect-clock CRB does not depend on the interval; the causal bound grows with it
    assert df["crb_m"].nunique() == 1
    assert kf["causal_bound_m"].is_monotonic_increasing
    sigma_m = 150e-12 * C_AIR_M_S
    assert (df["crb_m"] > sigma_m).all() and (df["rmse_over_crb"] > 1).all()
    text = format_table(df)
    assert text.count("\n") == 1 + len(df) and "91.8/58.2" in text


def test_main_prints_the_table_and_reports_a_missing_sample(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--samples", str(SAMPLES), "--methods", "tdoa-kf"]) == 0
    out = capsys.readouterr().out
    assert out.count("tdoa-kf") == 3
    assert main(["--samples", str(tmp_path), "--methods", "tdoa-kf"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: sample ") and "does not exist" in err[-1]


def test_tick_noise_figure_is_consistent() -> None:
    # the CRB's sigma is the configured stamp noise times c; 150 ps is 9.6 ticks
    assert 150e-12 / TICK_S == pytest.approx(9.58, abs=0.01)

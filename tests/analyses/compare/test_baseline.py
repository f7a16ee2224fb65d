"""Baselines: storage, the paired block-bootstrap decision, and the regression gate end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analyses.compare.baseline import decode_fixes, encode_fixes, load_baseline, save_baseline
from analyses.compare.checks import ChangedLogError, NothingMatchedError, compare_to_baseline
from analyses.compare.decision import Verdict, block_length, bootstrap_interval, decide
from analyses.compare.run import Failure, LogResult, MethodRun, Run, assemble
from analyses.compare.tolerance import BaselineError, Tolerance
from analyses.metrics.accuracy import mean_m
from tests.support.paths import SAMPLES
from workbench import __version__
from workbench.cli.compare import main
from workbench.pipelines.registry import get_method

PAPER = SAMPLES / "paper-tdoa-100ms.mcap"


def _ar1(rng: np.random.Generator, n: int, phi: float, sd_m: float) -> np.ndarray:
    """Return an AR(1) series (n,) with lag-1 correlation ``phi`` and marginal sd ``sd_m``."""
    shocks = rng.normal(0.0, sd_m * np.sqrt(1 - phi**2), n)
    x = np.empty(n)
    x[0] = rng.normal(0.0, sd_m)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + shocks[i]
    return x


def _fixes(err_m: np.ndarray, resid_m: np.ndarray | None = None, t0_ns: int = 0) -> pd.DataFrame:
    n = len(err_m)
    ok = np.isfinite(err_m) if resid_m is None else np.isfinite(resid_m)
    return pd.DataFrame({
        "t_ns": t0_ns + np.arange(n, dtype=np.int64) * 100_000_000, "tag": "T1",
        "seq": np.arange(n, dtype=np.int64) % 256, "ok": ok,
        "x_m": np.linspace(0, 1, n), "y_m": np.linspace(1, 2, n), "z_m": np.full(n, np.nan),
        "err_m": err_m, "residual_rms_m": np.full(n, 0.01) if resid_m is None else resid_m,
        "truth_x_m": np.zeros(n), "truth_y_m": np.zeros(n),
    })


def _result(fixes: pd.DataFrame, label: str = "tdoa-kf", failures: tuple[Failure, ...] = (),
            sha256: str = "abc"):
    run = Run(label, "tdoa-kf", get_method("tdoa-kf").config)
    log = LogResult("site.mcap", "site.mcap", sha256, 2, (),
                    (MethodRun(label, "tdoa-kf", "", 1.0, fixes),) if fixes is not None else (),
                    failures)
    return assemble([log], [run])


def _baseline(tmp_path: Path, fixes: pd.DataFrame):
    return load_baseline(save_baseline(_result(fixes), tmp_path / "b.json"))


def test_noise_alone_does_not_trip_the_bootstrap_but_an_iid_bootstrap_would() -> None:
    # Paired differences that are pure zero-mean AR(1) noise, phi = 0.9 (clock-model errors
    # persist over ~10 fixes), 1000 fixes. The mean's true standard error is
    # sd * sqrt((1 + phi) / (1 - phi) / n). A block of twice the integrated autocorrelation
    # time keeps about 0.85 of that spread (the lags beyond a block are lost), so a 95 %
    # interval excludes 0 from above in about P(Z > 1.96 * 0.85) = 5 % of trials: about 2 of
    # 40 expected, 5 allowed (P(X >= 6) < 2 % for Binomial(40, 0.05)). Resampling the fixes
    # as independent keeps 1 / sqrt(19) = 0.23 of it: P(Z > 0.45) = 33 %, about 13 of 40
    # expected, at least 8 required (P(X <= 7) < 5 %); its interval is about 0.85 * 4.4 =
    # 3.7 times narrower.
    block_hits = iid_hits = 0
    ratios = []
    for trial in range(40):
        rng = np.random.default_rng([11, trial])
        base = 0.2 + 0.05 * np.abs(rng.normal(size=1000))
        new = base + _ar1(rng, 1000, 0.9, 0.02)
        kwargs = dict(paired=True, n_boot=200, confidence=0.95, rng=rng)
        _, low, high = bootstrap_interval(base, new, mean_m, block=block_length(new - base),
                                          **kwargs)
        _, iid_low, iid_high = bootstrap_interval(base, new, mean_m, block=1, **kwargs)
        block_hits += low > 0
        iid_hits += iid_low > 0
        ratios.append((high - low) / (iid_high - iid_low))
    assert block_hits <= 5
    assert iid_hits >= 8
    assert np.median(ratios) >= 3.0


def test_a_real_shift_beyond_tolerance_is_flagged_through_the_same_noise() -> None:
    # A 2 cm worsening under the noise above: the mean's standard error is
    # 0.02 * sqrt(19 / 300) = 5 mm, so the shift is 4 standard errors away from 0.
    rng = np.random.default_rng(5)
    base = 0.2 + 0.05 * np.abs(rng.normal(size=300))
    new = base + 0.02 + _ar1(rng, 300, 0.9, 0.02)
    delta, low, high = bootstrap_interval(base, new, mean_m, paired=True,
                                          block=block_length(new - base), n_boot=500,
                                          confidence=0.95, rng=rng)
    assert low > 0 and delta == pytest.approx(np.mean(new - base))
    assert decide(delta, low, high, 0.005, higher_is_better=False) is Verdict.REGRESSED
    assert decide(-delta, -high, -low, 0.005, higher_is_better=True) is Verdict.REGRESSED
    assert decide(-delta, -high, -low, 0.005, higher_is_better=False) is Verdict.IMPROVED
    # within tolerance
    assert decide(delta, low, high, 0.05, higher_is_better=False) is Verdict.SAME


def test_block_length_follows_the_correlation_of_the_differences() -> None:
    rng = np.random.default_rng(3)
    assert block_length(np.zeros(500)) == 1
    white = block_length(rng.normal(size=1000))
    assert white == int(np.ceil(1000 ** (1 / 3)))
    # AR(1) phi = 0.9: integrated time (1 + phi) / (1 - phi) = 19, so a block of about 38
    assert 20 <= block_length(_ar1(rng, 4000, 0.9, 1.0)) <= 70


def test_the_baseline_keeps_every_fix_compactly_with_method_variant_and_version(
        tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    err = np.abs(rng.normal(0.1, 0.05, 2000))
    err[::17] = np.nan
    fixes = _fixes(err)
    path = save_baseline(_result(fixes), tmp_path / "b.json")
    raw = json.loads(path.read_text())
    assert raw["workbench_version"] == __version__
    (entry,) = raw["entries"]
    assert (entry["log"], entry["label"], entry["method"]) == ("site.mcap", "tdoa-kf",
                                                                "tdoa-kf")
    assert entry["config"]["clock_model"] == "kf" and entry["metrics"]["fixes"] == 2000 - 118
    # float32 values and deflated deltas: well under the 72 bytes of nine float64 columns
    assert path.stat().st_size / len(fixes) < 36
    back = decode_fixes(entry["fixes"], "test")
    for col in ("t_ns", "seq", "ok", "tag"):
        assert (back[col].to_numpy() == fixes[col].to_numpy()).all()
    np.testing.assert_array_equal(back["err_m"].to_numpy(), err.astype(np.float32))


@pytest.mark.parametrize(("content", "message"), [
    (None, "does not exist"),
    ("{not json", "is not JSON"),
    ('{"format": "other"}', "is not a uwb-compare baseline"),
    ('{"format": "uwb-compare-baseline", "format_version": 99}', "version 99 is not supported"),
    ('{"format": "uwb-compare-baseline", "format_version": 1, "entries": [{"log": "a"}]}',
     "entry 0: missing or bad field"),
])
def test_a_bad_baseline_file_is_refused_naming_the_problem(tmp_path: Path, content: str | None,
                                                           message: str) -> None:
    path = tmp_path / "b.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(BaselineError, match=message):
        load_baseline(path)


def test_damaged_stored_fixes_are_refused() -> None:
    good = encode_fixes(_fixes(np.full(10, 0.1)))
    with pytest.raises(BaselineError, match="stored fixes are damaged"):
        decode_fixes({**good, "npz_base64": good["npz_base64"][:40]}, "b.json entry 0")
    with pytest.raises(BaselineError, match="do not have n = 11 rows"):
        decode_fixes({**good, "n": 11}, "b.json entry 0")


def test_fixes_that_cannot_be_paired_are_compared_unpaired(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    err = np.abs(rng.normal(0.1, 0.03, 400))
    baseline = _baseline(tmp_path, _fixes(err))
    moved = _fixes(err + 0.05, t0_ns=7)  # every frame key differs: nothing pairs
    checks = compare_to_baseline(_result(moved), baseline).checks
    assert not any(c.paired for c in checks)
    rmse = next(c for c in checks if c.metric == "rmse_m")
    assert rmse.verdict is Verdict.REGRESSED and rmse.delta > 0.04


def test_a_run_that_fails_on_a_baselined_log_fails_the_gate(tmp_path: Path) -> None:
    baseline = _baseline(tmp_path, _fixes(np.full(50, 0.1)))
    broken = _result(None, failures=(Failure("site.mcap", "tdoa-kf", "solver exploded"),))
    comparison = compare_to_baseline(broken, baseline)
    (check,) = comparison.regressions
    assert check.verdict is Verdict.FAILED and "solver exploded" in check.describe()


def test_an_unreadable_log_fails_the_entries_its_runs_match_and_misses_the_others(
        tmp_path: Path) -> None:
    fixes = _fixes(np.full(50, 0.1))
    runs = [Run(m, m, get_method(m).config) for m in ("tdoa-kf", "tdoa-chan")]
    both = LogResult("site.mcap", "site.mcap", "abc", 2, (),
                     tuple(MethodRun(r.label, r.method, "", 1.0, fixes) for r in runs), ())
    baseline = load_baseline(save_baseline(assemble([both], runs), tmp_path / "b.json"))
    unreadable = _result(None, failures=(Failure("site.mcap", "", "not an MCAP file"),),
                         sha256="")
    comparison = compare_to_baseline(unreadable, baseline)
    assert [(c.baseline_label, c.verdict) for c in comparison.checks] == [
        ("tdoa-kf", Verdict.FAILED), ("tdoa-chan", Verdict.MISSING)]
    assert comparison.failing == list(comparison.checks)
    allowed = compare_to_baseline(unreadable, baseline, allow_missing=True)
    assert [c.baseline_label for c in allowed.failing] == ["tdoa-kf"]


def test_a_baseline_that_nothing_matches_is_refused(tmp_path: Path) -> None:
    fixes = _fixes(np.full(50, 0.1))
    baseline = _baseline(tmp_path, fixes)  # site.mcap, tdoa-kf
    kf = _result(fixes)
    elsewhere = dataclasses.replace(kf.results[0], name="elsewhere.mcap")
    with pytest.raises(NothingMatchedError, match=r"no log of this comparison \(elsewhere.mcap\)"):
        compare_to_baseline(assemble([elsewhere], kf.runs), baseline)
    chan = Run("tdoa-chan", "tdoa-chan", get_method("tdoa-chan").config)
    other_method = LogResult("site.mcap", "site.mcap", "abc", 2, (),
                             (MethodRun("tdoa-chan", "tdoa-chan", "", 1.0, fixes),), ())
    with pytest.raises(NothingMatchedError, match="holds tdoa-kf, this comparison runs tdoa-chan"):
        compare_to_baseline(assemble([other_method], [chan]), baseline)


def test_a_changed_log_is_compared_only_when_allowed(tmp_path: Path) -> None:
    fixes = _fixes(np.full(50, 0.1))
    baseline = _baseline(tmp_path, fixes)
    changed = _result(fixes, sha256="def")
    with pytest.raises(ChangedLogError, match="site.mcap: not the same content"):
        compare_to_baseline(changed, baseline)
    comparison = compare_to_baseline(changed, baseline, allow_changed_logs=True)
    assert {c.verdict for c in comparison.checks} == {Verdict.SAME} and not comparison.failing
    assert comparison.notes == ("site.mcap: the log's content differs from the baseline's "
                                "(sha256); compared anyway",)


def test_without_truth_the_gate_uses_the_residuals(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    resid = np.abs(rng.normal(0.02, 0.005, 300))
    baseline = _baseline(tmp_path, _fixes(np.full(300, np.nan), resid))
    same = compare_to_baseline(_result(_fixes(np.full(300, np.nan), resid)), baseline)
    assert [c.metric for c in same.checks] == ["residual_median_m", "residual_mean_m",
                                               "availability_pct"]
    assert not same.regressions
    worse = compare_to_baseline(_result(_fixes(np.full(300, np.nan), resid * 1.6)), baseline,
                                Tolerance(abs_m=0.002))
    assert {c.metric for c in worse.regressions} == {"residual_median_m", "residual_mean_m"}


@pytest.fixture()
def wrong_q(tmp_path: Path) -> Path:
    # The KF's process noise set 1000x (h0) and 10^4x (h-2) above the TCXO the sample was
    # simulated with: the filter follows each SYNC's timestamp noise instead of averaging it.
    path = tmp_path / "wrong-q.toml"
    path.write_text('name = "wrong-q"\nmethod = "tdoa-kf"\n[clock]\nh0 = 2e-16\nhm2 = 2e-16\n')
    return path


def test_a_worse_variant_is_flagged_and_an_identical_rerun_passes(tmp_path: Path, wrong_q: Path,
                                                                 capsys) -> None:
    base = tmp_path / "baseline.json"
    common = [str(PAPER), "--method", "tdoa-kf", "--window", "0:30", "--jobs", "1"]
    assert main([*common, "--save-baseline", str(base)]) == 0
    capsys.readouterr()

    assert main([*common, "--baseline", str(base)]) == 0
    out, err = capsys.readouterr()
    assert "7 checks against the baseline: 7 same" in out and "regression" not in err

    assert main([*common, "--config", str(wrong_q), "--baseline", str(base),
                 "--out", str(tmp_path / "out")]) == 1
    out, err = capsys.readouterr()
    regressions = [line for line in err.splitlines() if line.startswith("regression: ")]
    assert any(line.startswith("regression: paper-tdoa-100ms.mcap tdoa-kf:wrong-q vs "
                               "tdoa-kf rmse_m: ") for line in regressions)
    table = pd.read_csv(tmp_path / "out" / "comparison.csv")
    default = table[table["label"] == "tdoa-kf"]
    assert len(default) == 7 and (default["verdict"] == "same").all()
    flagged = table[(table["label"] == "tdoa-kf:wrong-q") & (table["verdict"] == "regressed")]
    assert {"rmse_m", "mean_m", "within_20cm_pct"} <= set(flagged["metric"])
    assert len(regressions) == len(flagged)

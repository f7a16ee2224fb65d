"""Clock identification on simulated logs: the simulator's truth through 40-bit wraps, an anchor
reboot and a sync-node reboot; a mixed site where "auto" beats the preset; the text report."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from workbench.clocks.base import NoiseSource
from workbench.clocks.identify import NoiseFigure
from workbench.logformat.reader import read_log
from workbench.model.errors import MethodError
from workbench.pipelines.clock_noise import format_noise, identify_log, noise_report
from workbench.pipelines.registry import configure, get_method
from workbench.replay.run import replay
from workbench.sim.session import run
from workbench.sim.sites import Oscillator, anchor_ids, site_scenario

TCXO = Oscillator(2e-19, 7e-21, 2e-20)
BAD = TCXO.scaled(100.0)


def _site() -> dict[str, Oscillator]:
    osc = {a: TCXO.scaled(0.7) for a in anchor_ids(5)}
    osc["A3"] = BAD
    osc["S0"] = TCXO
    return osc


def _agrees(fig: NoiseFigure, truth: float) -> bool:
    """Within 4 of the estimator's standard errors (log ratio), or under a reported bound."""
    if fig.upper_bound:
        return truth <= fig.value
    # flicker FM, which the simulator adds and the fit bounds, shifts the others a little
    return abs(math.log(fig.value / truth)) <= 4.0 * fig.se / fig.value + 0.1


@pytest.fixture(scope="module")
def rebooted_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    text = site_scenario(seed=3, duration_s=150.0, sync_ms=100.0, oscillators=_site())
    text += '[[reboot]]\nnode = "A2"\nat_s = 40.0\ndown_s = 1.0\n'
    text += '[[reboot]]\nnode = "S0"\nat_s = 100.0\ndown_s = 1.0\n'
    folder = tmp_path_factory.mktemp("clock_noise")
    (folder / "site.toml").write_text(text)
    run(folder / "site.toml", folder / "site.mcap")
    return folder / "site.mcap"


def test_identification_matches_the_simulator_across_wraps_and_reboots(rebooted_log: Path) -> None:
    lg = read_log(rebooted_log)
    assert lg.survey is not None
    idents = identify_log(lg.rx, lg.tx, lg.survey, boot=lg.boot)
    assert len(idents) == 2  # the sync node's reboot starts a second time base
    first = idents[0]
    assert sum(n.anchor == "A2" for n in first.columns) == 2  # A2's two power-ups
    truth = _site()
    checked = 0
    for ident in idents:
        for n in ident.columns:
            if not n.identified:
                continue
            t = truth[n.anchor]
            assert _agrees(n.hm2, t.h_2), (n.anchor, n.hm2, t.h_2)
            assert _agrees(n.h0, t.h0), (n.anchor, n.h0, t.h0)
            checked += 1
    assert checked >= 10


def test_auto_noise_beats_the_preset_on_a_mixed_site(rebooted_log: Path) -> None:
    # The preset gives the bad crystal's TDoAs a TCXO's weight; "auto" gives it its own Q.
    # 1300 fixes: an RMSE's standard error is about 2 %; the gain must exceed 10 of them.
    lg = read_log(rebooted_log)
    method = get_method("tdoa-kf")
    rmse = {}
    for noise in ("auto", "tcxo"):
        est = replay(lg, method, config=configure(method, {"clock": {"noise": noise}})).estimates
        ok = est["status"] == "ok"
        rmse[noise] = float(np.sqrt(np.mean(est.loc[ok, "err_m"] ** 2)))
    assert rmse["auto"] < 0.8 * rmse["tcxo"], rmse


def test_the_report_prints_each_clock_with_bounds_marked(rebooted_log: Path) -> None:
    lg = read_log(rebooted_log)
    assert lg.survey is not None
    rep = noise_report(lg.rx, lg.tx, lg.survey, boot=lg.boot)
    lines = format_noise(rep.table)
    assert len(lines) == len(rep.table) + 1
    assert any(line.startswith("sync node") for line in lines)
    a3 = rep.table[(rep.table["anchor"] == "A3") & ~rep.table["common"]].iloc[0]
    # the bad crystal's own oscillator at 1 s: sqrt(h0 / 2 + 2 pi^2 / 3 h-2 + 2 ln2 h-1)
    true_1s = math.sqrt(BAD.h0 / 2 + 2 * math.pi**2 / 3 * BAD.h_2 + 2 * math.log(2) * BAD.h_1)
    assert a3["adev_1s"] == pytest.approx(true_1s, rel=0.5)
    assert set(rep.allan["anchor"]) >= set(anchor_ids(5))


def test_auto_is_the_default_and_explicit_figures_mean_manual() -> None:
    for name in ("tdoa-kf", "tdoa-rts", "tdoa-chan"):
        assert get_method(name).config.clock.noise is NoiseSource.AUTO
    method = get_method("tdoa-kf")
    assert configure(method, {"clock": {"h0": 4e-19}}).clock.noise is NoiseSource.MANUAL
    crystal = configure(method, {"clock": {"noise": "crystal", "h0": 4e-19}})
    assert crystal.clock.noise is NoiseSource.CRYSTAL
    with pytest.raises(MethodError, match=r"clock\.noise = 'quartz': choose one of auto"):
        configure(method, {"clock": {"noise": "quartz"}})


def test_a_replay_and_its_summary_identify_each_time_base_once(
    rebooted_log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from workbench.clocks import identify
    from workbench.pipelines.clock_noise import noise_lines

    calls = []
    inner = identify._identify

    def counting(syncs: object, min_syncs: int) -> object:
        calls.append(min_syncs)
        return inner(syncs, min_syncs)  # type: ignore[arg-type]

    monkeypatch.setattr(identify, "_identify", counting)
    monkeypatch.setattr(identify, "_CACHE", {})
    lg = read_log(rebooted_log)
    assert lg.survey is not None
    result = replay(lg, get_method("tdoa-rts"))
    n_after_replay = len(calls)
    assert n_after_replay == 2  # two sync-node time bases
    lines = noise_lines(lg.rx, lg.tx, result.survey, result.config, lg.boot)
    noise_report(lg.rx, lg.tx, lg.survey, boot=lg.boot)  # what the Rerun Allan plot asks for
    assert len(calls) == n_after_replay and len(lines) > 1

"""End to end: determinism, the link stage, ``uwb-sim --out`` logs, and the bundled samples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from simcheck import ANCHORS, paper_text

from tests.support.paths import SAMPLES
from workbench.cli.samples import scenario_files
from workbench.cli.sim import main
from workbench.logformat.reader import read_log
from workbench.sim.scenario import load_scenario, parse_scenario
from workbench.sim.session import deliver_world
from workbench.sim.world import simulate

SAMPLES = SAMPLES
FAULTY = paper_text(
    'kind = "tdoa-periodic"',
    radio="",
    duration_s=6.0,
    extra=(
        '[[reboot]]\nnode = "A2"\nat_s = 2.0\n'
        "[link]\ngarble_byte_prob = 0.001\nlose_line_prob = 0.01\nduplicate_line_prob = 0.01\n"
        "[link.gateway.A1]\ndisconnects = [[3.0, 0.5]]\n"
    ),
)


def _delivered(text: str) -> dict[str, list[tuple[int, bytes]]]:
    world = simulate(parse_scenario(text))
    return {gw: s.chunks for gw, s in deliver_world(world).items()}


def test_same_seed_gives_identical_output_and_another_seed_does_not() -> None:
    a, b = _delivered(FAULTY), _delivered(FAULTY)
    assert a == b
    c = _delivered(FAULTY.replace("seed = 7", "seed = 8"))
    assert c.keys() == a.keys() and all(a[g] != c[g] for g in a)


def test_link_faults_and_disconnects_come_from_the_link_table() -> None:
    streams = deliver_world(simulate(parse_scenario(FAULTY)))
    assert streams["A1"].disconnects and not streams["A2"].disconnects
    assert sum(s.injected.get("garbled_bytes", 0) for s in streams.values()) > 0
    start = parse_scenario(FAULTY).host.start_ns
    assert streams["A1"].disconnects[0][0] == start + 3_000_000_000


def test_cli_writes_the_log_the_recorder_would(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    text = paper_text('kind = "tdoa-periodic"', radio="", duration_s=3.0)
    scenario = tmp_path / "sc.toml"
    scenario.write_text(text)
    out = tmp_path / "session.mcap"
    assert main([str(scenario), "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {out}")
    log = read_log(out)
    world = simulate(load_scenario(scenario))
    assert log.scenario_toml == text
    assert log.gateways == {g: f"sim://{g}" for g in ("A1", "A2", "A3", "S0")}
    assert log.survey is not None and log.survey.anchors == ANCHORS
    for gw, g in world.gateways.items():
        raw = b"".join(c.data for c in log.raw_chunks(gw))
        assert raw == b"".join(g.lines)  # clean link: every byte, in order
    assert len(log.rx) == sum(
        line.count(b",RX,") for g in world.gateways.values() for line in g.lines
    )
    assert np.array_equal(log.truth["t_ns"].to_numpy(), world.truth.t_ns)
    assert np.allclose(log.truth["y_m"].to_numpy(), 2.0)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["missing.toml", "--out", "x.mcap"], "does not exist"),
        (["{sc}"], "nothing to do"),
        (["{bad}", "--out", "x.mcap"], "radio.timestamp_noise_ps"),
        (["{sc}", "--serve-pty", "--speed", "0"], "--speed 0.0 must be > 0"),
        (["{sc}", "--survey-out", "/nonexistent-dir/site.toml"], "cannot write"),
    ],
)
def test_cli_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture, argv: list[str], match: str
) -> None:
    (tmp_path / "sc.toml").write_text(paper_text('kind = "twr"', duration_s=1.0))
    (tmp_path / "bad.toml").write_text(paper_text('kind = "twr"', radio="timestamp_noise_ps = -5"))
    args = [a.format(sc=tmp_path / "sc.toml", bad=tmp_path / "bad.toml") for a in argv]
    assert main([str(tmp_path / a) if a == "missing.toml" else a for a in args]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and match in err and err.count("\n") == 1


def test_cli_writes_the_scenarios_survey_for_the_recorder(tmp_path: Path) -> None:
    from workbench.model.survey import load_survey

    scenario = SAMPLES / "drone-flight.toml"
    site = tmp_path / "site.toml"
    assert main([str(scenario), "--survey-out", str(site)]) == 0
    assert load_survey(site) == load_scenario(scenario).survey


def test_bundled_samples_are_small_and_complete() -> None:
    files = scenario_files(SAMPLES)
    assert {f.stem for f in files} >= {
        "paper-tdoa-100ms",
        "paper-tdoa-300ms",
        "paper-tdoa-500ms",
        "paper-twr-calibration",
        "drone-flight",
    }
    assert all(f.with_suffix(".mcap").is_file() for f in files)
    assert sum(f.with_suffix(".mcap").stat().st_size for f in files) < 10_000_000
    for interval in (100, 300, 500):
        sc = load_scenario(SAMPLES / f"paper-tdoa-{interval}ms.toml")
        assert sc.protocol.sync_interval_ms == interval
        assert sc.protocol.range_delay_ms == interval - 1
        world = simulate(sc)
        for a in ANCHORS:
            assert sum(b",RX,RANGE," in line for line in world.gateways[a].lines) >= 1000
    drone = load_scenario(SAMPLES / "drone-flight.toml")
    assert drone.survey.dimensions == 3 and len(drone.survey.anchors) >= 4 and len(drone.tags) >= 2


def test_committed_sample_matches_the_simulator() -> None:
    # Golden check: regenerate with `make samples` (and say why) when the physics changes.
    path = SAMPLES / "paper-tdoa-100ms.mcap"
    streams = deliver_world(simulate(load_scenario(path.with_suffix(".toml"))))
    for gw, s in streams.items():
        assert [(c.t_ns, c.data) for c in read_log(path, tables=set()).raw_chunks(gw)] == s.chunks

"""Benchmark: oscillator identification and the clock models against their bounds, simulated.

Sites (workbench/sim/sites.py, 5 anchors in 2-D, oscillators off every preset):
``tcxo`` (0.6x RADIO.md's TCXO variances), ``crystal`` (1.7x the simulator's crystal),
``mixed`` (TCXOs and one crystal with 10x their Allan deviation, 100x variance); the sync
node is a TCXO everywhere. For each site and SYNC interval (100 / 250 / 500 ms) the script
prints, per anchor, identified / true h0 and h-2 ("<" an upper bound) after 60 s and 300 s,
and the RMSE of tdoa-kf and tdoa-rts for a static tag and one at 1.5 m/s against the
causal and offline bounds (analyses/table2/bounds.py, the simulator's true noise).

    python benchmarks/bench_clock_id.py [--sites tcxo,crystal,mixed] [--syncs 100,250,500]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from analyses.table2.bounds import arrival_sigmas_m
from workbench.clocks.identify import identify_clocks
from workbench.epochs.assembly import assemble_epochs
from workbench.logformat.reader import read_log
from workbench.pipelines.config import MethodConfig
from workbench.replay.run import replay
from workbench.sim.session import run
from workbench.sim.sites import Oscillator, anchor_ids, anchor_positions_m, site_scenario
from workbench.solvers.crb import crb_tdoa_weighted

TCXO = Oscillator(2e-19, 7e-21, 2e-20)
CRYSTAL = Oscillator(5e-18, 1.75e-19, 5e-19)
RATE_HZ = 10.0
RANGE_DELAY_MS = 3.0
SLOT_MS = 2.0  # the simulator's default slot offset per tag


def site(name: str, n_anchors: int = 5) -> dict[str, Oscillator]:
    """Return every node's oscillator of the named site."""
    ids = anchor_ids(n_anchors)
    if name == "tcxo":
        osc = {a: TCXO.scaled(0.6) for a in ids}
    elif name == "crystal":
        osc = {a: CRYSTAL.scaled(1.7) for a in ids}
    elif name == "mixed":
        osc = {a: TCXO.scaled(0.8) for a in ids}
        osc[ids[2]] = TCXO.scaled(80.0)
    else:
        raise SystemExit(f"error: unknown site {name!r}; sites: tcxo, crystal, mixed")
    osc["S0"] = TCXO
    return osc


def simulate(folder: Path, name: str, sync_ms: float, duration_s: float, seed: int) -> Path:
    """Return the path of the simulated log of a site."""
    text = site_scenario(
        seed=seed,
        duration_s=duration_s,
        sync_ms=sync_ms,
        oscillators=site(name),
        rate_hz=RATE_HZ,
        range_delay_ms=RANGE_DELAY_MS,
        speed_m_s=1.5,
    )
    scen = folder / f"{name}-{sync_ms:g}-{duration_s:g}.toml"
    scen.write_text(text)
    out = scen.with_suffix(".mcap")
    run(scen, out)
    return out


def ratio_text(fig_value: float, bound: bool, truth: float) -> str:
    """Return identified / true, with "<" for an upper bound."""
    return ("<" if bound else " ") + f"{fig_value / truth:5.2f}"


def identification(path: Path, name: str) -> list[str]:
    """Return one line per anchor: identified / true h0 and h-2 and the stamp sigma."""
    lg = read_log(path, tables={"rx", "tx", "boot"})
    assert lg.survey is not None
    cfg = MethodConfig()
    parts, _ = assemble_epochs(lg.rx, lg.tx, lg.survey, cfg.epochs, None, lg.boot, 10.0)
    ident = identify_clocks(parts[0].syncs)
    truth = site(name)
    out = []
    for n in ident.columns:
        t = truth[n.anchor]
        out.append(
            f"  {n.anchor}: h0 {ratio_text(n.h0.value, n.h0.upper_bound, t.h0)}  "
            f"h-2 {ratio_text(n.hm2.value, n.hm2.upper_bound, t.h_2)}  "
            f"sigma_ts {n.sigma_ts_ps.text('{:.0f}')} ps"
        )
    return out


def bounds_m(name: str, sync_ms: float, xy: np.ndarray, slot: int) -> tuple[float, float]:
    """Return (causal, offline) RMSE bounds, m, over the fixes at ``xy`` (n, 2) of a tag."""
    truth = site(name)
    ids = anchor_ids(5)
    per_sync = max(1, int(round(RATE_HZ * sync_ms / 1000.0)))
    leads = (RANGE_DELAY_MS + slot * SLOT_MS + np.arange(per_sync) * 1000.0 / RATE_HZ) / 1000.0
    h0 = np.array([truth[a].h0 for a in ids])
    hm2 = np.array([truth[a].h_2 for a in ids])
    causal, offline = arrival_sigmas_m(sync_ms / 1000.0, leads, h0, hm2, 150.0)
    anchors = np.array(anchor_positions_m(5))
    p = np.column_stack([xy, np.zeros(len(xy))])
    out = []
    for sig in (causal, offline):
        crb2 = [np.mean(np.asarray(crb_tdoa_weighted(anchors, p, s, 2)) ** 2) for s in sig]
        out.append(float(np.sqrt(np.mean(crb2))))
    return out[0], out[1]


def accuracy(path: Path, name: str, sync_ms: float) -> list[str]:
    """Return lines: RMSE of tdoa-kf and tdoa-rts per tag against the bounds."""
    lg = read_log(path)
    out = []
    for method in ("tdoa-kf", "tdoa-rts"):
        est = replay(lg, method).estimates
        cells = []
        for slot, tag in enumerate(("T1", "T2")):
            e = est[(est["tag"] == tag) & (est["status"] == "ok")]
            e = e[np.isfinite(e["err_m"])]
            rmse = float(np.sqrt(np.mean(e["err_m"] ** 2)))
            xy = e[["truth_x_m", "truth_y_m"]].to_numpy()
            causal, offline = bounds_m(name, sync_ms, xy, slot)
            bound = causal if method == "tdoa-kf" else offline
            cells.append(f"{tag} {rmse:.3f} m = {rmse / bound:.2f}x bound {bound:.3f}")
        out.append(f"  {method:<9} " + "   ".join(cells))
    return out


def main() -> None:
    """Print identification ratios and RMSE / bound per site and SYNC interval."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sites", default="tcxo,crystal,mixed")
    ap.add_argument("--syncs", default="100,250,500")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in args.sites.split(","):
            for sync_ms in (float(s) for s in args.syncs.split(",")):
                print(f"site {name}, SYNC {sync_ms:g} ms")
                for duration in (60.0, 300.0):
                    path = simulate(folder, name, sync_ms, duration, args.seed)
                    print(f" identified / true after {duration:g} s")
                    print("\n".join(identification(path, name)))
                    if duration == 60.0:
                        print("\n".join(accuracy(path, name, sync_ms)))


if __name__ == "__main__":
    main()

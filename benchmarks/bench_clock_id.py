"""Benchmark: oscillator identification and the clock models against their bounds, simulated.

Sites (workbench/sim/sites.py, 5 anchors in 2-D, oscillators off every preset):
``tcxo`` (0.6x RADIO.md's TCXO variances), ``crystal`` (1.7x the simulator's crystal),
``mixed`` (TCXOs and one crystal with 10x their Allan deviation, 100x variance); the sync
node is a TCXO everywhere. For each site and SYNC interval (100 / 250 / 500 ms) the script
prints, per anchor, identified / true h0 and h-2 ("<" an upper bound) after 60 s and 300 s,
and the RMSE of tdoa-kf and tdoa-rts for a static tag and one at 1.5 m/s against the
causal and offline bounds (analyses/table2/bounds.py, the simulator's true noise).

    python benchmarks/bench_clock_id.py [--sites tcxo,crystal,mixed] [--syncs 100,250,500]
    python benchmarks/bench_clock_id.py --expected 40   # the identification's spread, costed
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from analyses.table2.bounds import arrival_sigmas_m
from analyses.table2.expected import (
    FixGeometry,
    SiteClocks,
    expected_ratios,
    identification_spread,
    identified_models,
    site_clocks,
    true_models,
)
from analyses.table2.sessions import session_ratios
from workbench.clocks.identify import identify_clocks
from workbench.epochs.assembly import assemble_epochs
from workbench.logformat.reader import Log, read_log
from workbench.pipelines.config import MethodConfig
from workbench.replay.run import replay
from workbench.sim.session import run
from workbench.sim.sites import (
    CIRCLE_CENTRE_XY,
    CIRCLE_RADIUS_M,
    STATIC_TAG_XY,
    Oscillator,
    anchor_ids,
    anchor_positions_m,
    site_scenario,
)
from workbench.solvers.crb import crb_tdoa_weighted

TCXO = Oscillator(2e-19, 7e-21, 2e-20)
CRYSTAL = Oscillator(5e-18, 1.75e-19, 5e-19)
RATE_HZ = 10.0
RANGE_DELAY_MS = 3.0
SLOT_MS = 2.0  # the simulator's default slot offset per tag
N_ANCHORS = 5
SPEED_M_S = 1.5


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
        speed_m_s=SPEED_M_S,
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


def leads_s(sync_ms: float, slot: int) -> np.ndarray:
    """Return the lead times, s, after a SYNC of the RANGEs of the tag in ``slot``."""
    per_sync = max(1, int(round(RATE_HZ * sync_ms / 1000.0)))
    return (RANGE_DELAY_MS + slot * SLOT_MS + np.arange(per_sync) * 1000.0 / RATE_HZ) / 1000.0


def bounds_m(
    name: str, sync_ms: float, xy: np.ndarray, slot: int, heard: np.ndarray | None = None,
    lead_idx: np.ndarray | None = None,
) -> tuple[float, float]:
    """Return (causal, offline) RMSE bounds, m, over the fixes at ``xy`` (n, 2) of a tag.

    Without ``heard`` every fix has every anchor and the leads are averaged; with ``heard``
    (n, K) bool and ``lead_idx`` (n,) each fix's bound is of its own anchors and lead.
    """
    truth = site(name)
    ids = anchor_ids(N_ANCHORS)
    leads = leads_s(sync_ms, slot)
    h0 = np.array([truth[a].h0 for a in ids])
    hm2 = np.array([truth[a].h_2 for a in ids])
    causal, offline = arrival_sigmas_m(sync_ms / 1000.0, leads, h0, hm2, 150.0)
    anchors = np.array(anchor_positions_m(N_ANCHORS))
    p = np.column_stack([xy, np.zeros(len(xy))])
    out = []
    for sig in (causal, offline):
        if heard is None or lead_idx is None:
            crb2 = [np.mean(np.asarray(crb_tdoa_weighted(anchors, p, s, 2)) ** 2) for s in sig]
            out.append(float(np.sqrt(np.mean(crb2))))
            continue
        each = np.empty(len(p))
        for i, (mask, j) in enumerate(zip(heard, lead_idx)):
            each[i] = float(np.asarray(crb_tdoa_weighted(anchors[mask], p[i], sig[j][mask], 2)))
        out.append(float(np.sqrt(np.mean(each**2))))
    return out[0], out[1]


def heard_and_leads(
    lg: Log, fixes: pd.DataFrame, tag: str, sync_ms: float, slot: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return (heard (n, K) bool, lead index (n,)): each fix's anchors and its lead after a SYNC."""
    ids = anchor_ids(N_ANCHORS)
    rx = lg.rx[(lg.rx["frame"] == "RANGE") & (lg.rx["src"] == tag)]
    got = rx.groupby("t_ns", observed=True)["node"].agg(lambda n: set(map(str, n)))
    sets = got.reindex(fixes["t_ns"].to_numpy())
    heard = np.array([[a in (s if isinstance(s, set) else ()) for a in ids] for s in sets])
    syncs = np.unique(lg.rx.loc[lg.rx["frame"] == "SYNC", "t_ns"].to_numpy())
    t = fixes["t_ns"].to_numpy()
    last = syncs[np.clip(np.searchsorted(syncs, t, side="right") - 1, 0, None)]
    lead = (t - last) * 1e-9
    leads = leads_s(sync_ms, slot)
    return heard, np.argmin(np.abs(lead[:, None] - leads[None, :]), axis=1)


def accuracy(path: Path, name: str, sync_ms: float) -> list[str]:
    """Return lines: RMSE of tdoa-kf and tdoa-rts per tag against the bounds.

    A fix that lost RANGE receptions has fewer anchors (with 3 in 2-D it is exactly
    determined, and a few such fixes metres off dominate a 60 s RMSE), and the bound of a
    fix with every anchor is no bound for it. The first ratio is over the fixes with every
    anchor against that bound; the second over every fix against the bound of each fix's own
    anchors (those that heard its RANGE) and lead; then the number of short fixes.
    """
    lg = read_log(path)
    out = []
    for method in ("tdoa-kf", "tdoa-rts"):
        est = replay(lg, method).estimates
        cells = []
        for slot, tag in enumerate(("T1", "T2")):
            e = est[(est["tag"] == tag) & (est["status"] == "ok")]
            e = e[np.isfinite(e["err_m"])]
            full = e[e["n_anchors"] == N_ANCHORS]
            rmse = float(np.sqrt(np.mean(full["err_m"] ** 2)))
            rmse_all = float(np.sqrt(np.mean(e["err_m"] ** 2)))
            xy = full[["truth_x_m", "truth_y_m"]].to_numpy()
            causal, offline = bounds_m(name, sync_ms, xy, slot)
            bound = causal if method == "tdoa-kf" else offline
            heard, lead_idx = heard_and_leads(lg, e, tag, sync_ms, slot)
            xy_all = e[["truth_x_m", "truth_y_m"]].to_numpy()
            c_all, o_all = bounds_m(name, sync_ms, xy_all, slot, heard, lead_idx)
            b_all = c_all if method == "tdoa-kf" else o_all
            cells.append(
                f"{tag} {rmse:.3f} m = {rmse / bound:.2f}x bound {bound:.3f}; "
                f"all {rmse_all:.3f} m = {rmse_all / b_all:.2f}x {b_all:.3f} "
                f"({len(e) - len(full)} short)"
            )
        out.append(f"  {method:<9} " + "   ".join(cells))
    return out


def site_clocks_of(name: str) -> SiteClocks:
    """Return the named site's clocks as the analyses take them."""
    return site_clocks({n: (o.h0, o.h_1, o.h_2) for n, o in site(name).items()}, "S0")


def tag_points_m(tag: str) -> np.ndarray:
    """Return the (n, 2) positions, m, of a tag's fixes: the static point or 24 on the circle."""
    if tag == "T1":
        return np.array([STATIC_TAG_XY])
    a = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    return np.column_stack([np.cos(a), np.sin(a)]) * CIRCLE_RADIUS_M + CIRCLE_CENTRE_XY


def expected(name: str, sync_ms: float, draws: int, seed: int) -> list[str]:
    """Return lines: the RMSE / bound the identification's spread costs, 60 s and 300 s, per tag."""
    clocks = site_clocks_of(name)
    anchors = np.array(anchor_positions_m(N_ANCHORS))[:, :2]
    out = []
    tags = ("T1", "T2")
    geos = [FixGeometry(anchors, tag_points_m(t), leads_s(sync_ms, s)) for s, t in enumerate(tags)]
    seeds = range(1000 * seed, 1000 * seed + draws)
    for duration in (60.0, 300.0):
        exp = expected_ratios(clocks, sync_ms / 1000.0, duration, geos, seeds)
        out += [f"  expected {duration:3.0f} s {t}: {e.text()}" for t, e in zip(tags, exp)]
    return out


def track_m(tag: str) -> Callable[[np.ndarray], np.ndarray]:
    """Return the tag's position (n, 2) m at times (n,) s: static, or circling at 1.5 m/s."""
    if tag == "T1":
        return lambda t: np.broadcast_to(np.array(STATIC_TAG_XY), (len(t), 2))
    omega = SPEED_M_S / CIRCLE_RADIUS_M
    return lambda t: (
        np.column_stack([np.cos(omega * t), np.sin(omega * t)]) * CIRCLE_RADIUS_M
        + CIRCLE_CENTRE_XY
    )


def sessions(name: str, sync_ms: float, draws: int, seed: int) -> list[str]:
    """Return lines: RMSE / bound of seeded 60 s clock sessions (identified noise), per tag."""
    clocks = site_clocks_of(name)
    anchors = np.array(anchor_positions_m(N_ANCHORS))[:, :2]
    tags = ("T1", "T2")
    geos = [FixGeometry(anchors, tag_points_m(t), leads_s(sync_ms, s)) for s, t in enumerate(tags)]
    seeds = range(1000 * seed, 1000 * seed + draws)
    out = []
    for label, models in (("identified", identified_models), ("true noise", None)):
        fn = models if models is not None else (lambda _: true_models(clocks))
        got = session_ratios(
            clocks, sync_ms / 1000.0, 60.0, geos, [track_m(t) for t in tags], seeds, fn
        )
        out += [f"  sessions 60 s {t} {label}: {e.text()}" for t, e in zip(tags, got)]
    return out


def spread(name: str, sync_ms: float, draws: int, seed: int) -> list[str]:
    """Return lines: how often the identified h0 and h-2 meet their targets, and their bounds
    hold the truth, over seeded series."""
    clocks = site_clocks_of(name)
    seeds = range(1000 * seed, 1000 * seed + draws)
    out = []
    for duration, within in ((60.0, 2.0), (300.0, 1.5)):
        h0, hm2 = identification_spread(clocks, sync_ms / 1000.0, duration, seeds)
        out.append(f"  {duration:3.0f} s h0  {h0.text(within)}")
        out.append(f"  {duration:3.0f} s h-2 {hm2.text(within)}")
    return out


#: The paper room of Table II (data_samples/paper-tdoa-*.toml): anchors, the static tag, and
#: per SYNC interval (ms) the session length (s); every RANGE 1 ms before the next SYNC.
PAPER_ANCHORS_M = np.array([[5.2, 4.3], [0.0, 0.0], [0.0, 4.3]])
PAPER_TAG_M = np.array([[0.0, 2.0]])
PAPER_DURATION_S = {100: 120.0, 300: 360.0, 500: 600.0}


def table2(draws: int, seed: int) -> list[str]:
    """Return lines: the RMSE / bound the identification's spread costs on Table II's sessions."""
    tcxo = (TCXO.h0, TCXO.h_1, TCXO.h_2)
    clocks = SiteClocks(("A1", "A2", "A3"), (tcxo,) * 3, tcxo)
    seeds = range(1000 * seed, 1000 * seed + draws)
    out = []
    for sync_ms, duration in PAPER_DURATION_S.items():
        geo = FixGeometry(PAPER_ANCHORS_M, PAPER_TAG_M, np.array([(sync_ms - 1) / 1000.0]))
        (exp,) = expected_ratios(clocks, sync_ms / 1000.0, duration, [geo], seeds)
        out.append(f"  Table II {sync_ms} ms, {duration:g} s: {exp.text()}")
    return out


def main() -> None:
    """Print identification ratios and RMSE / bound per site and SYNC interval."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sites", default="tcxo,crystal,mixed")
    ap.add_argument("--syncs", default="100,250,500")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument(
        "--expected",
        type=int,
        default=0,
        metavar="DRAWS",
        help="instead of the replays, the RMSE / bound the identification's spread costs "
        "over DRAWS seeded SYNC series per cell (analyses/table2/expected.py)",
    )
    ap.add_argument(
        "--sessions",
        type=int,
        default=0,
        metavar="DRAWS",
        help="instead of the replays, RMSE / bound of DRAWS seeded 60 s clock sessions per "
        "cell (clock layer and linearised fixes, every anchor; analyses/table2/expected.py)",
    )
    ap.add_argument(
        "--spread",
        type=int,
        default=0,
        metavar="DRAWS",
        help="instead of the replays, the identified / true h0 and h-2 of every anchor over "
        "DRAWS seeded SYNC series per cell: how often each is resolved and within its target, "
        "how often its upper bounds hold the truth, and their median bound / truth",
    )
    ap.add_argument(
        "--table2",
        type=int,
        default=0,
        metavar="DRAWS",
        help="instead, the RMSE / bound the identification's spread costs on Table II's "
        "paper-room sessions (3 anchors, RADIO.md's TCXOs), over DRAWS seeded SYNC series",
    )
    args = ap.parse_args()
    if args.table2:
        print("\n".join(table2(args.table2, args.seed)))
        return
    studies = {"spread": spread, "sessions": sessions, "expected": expected}
    study = next((k for k in studies if getattr(args, k)), None)
    if study is not None:
        for name in args.sites.split(","):
            for sync_ms in (float(s) for s in args.syncs.split(",")):
                print(f"site {name}, SYNC {sync_ms:g} ms")
                print("\n".join(studies[study](name, sync_ms, getattr(args, study), args.seed)))
        return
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

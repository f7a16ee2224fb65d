"""Benchmark: replay a 10-minute, 8-anchor, 10-tag, 50 Hz TDoA log end to end (read -> fixes).

Prints radio events/s (RX + TX lines of the log per wall second of read + replay), the
seconds of each stage, the solve stage's microseconds per fix with the batched
Gauss-Newton solver next to scipy TRF's (tdoa-kf-trf, on the first frames), the peak resident
memory of the replay process, and a profile of where the replay's time goes.

    python benchmarks/bench_replay.py [--log LOG.mcap] [--method tdoa-kf] [--keep OUT.mcap]

Without --log the log is simulated first (the scenario of bench_sim.py), in a
separate process so that its memory does not count.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_sim import scenario_text

GENERATE = """
import sys
from workbench.sim.scenario import parse_scenario
from workbench.sim.session import deliver_world, write_log
from workbench.sim.world import simulate
sc = parse_scenario(open(sys.argv[1]).read(), "bench")
world = simulate(sc)
print(write_log(sys.argv[2], world, deliver_world(world)).lines)
"""


def make_log(path: Path, args: argparse.Namespace) -> None:
    """Simulate the benchmark session into ``path`` in a child process."""
    scen = path.with_suffix(".toml")
    scen.write_text(scenario_text(args.duration, args.anchors, args.tags, args.rate))
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", GENERATE, str(scen), str(path)],
        check=True,
        capture_output=True,
        text=True,
    )
    print(f"simulated {out.stdout.strip()} lines in {time.perf_counter() - t0:.1f} s -> {path}")


def trf_us_per_fix(lg: Any, frames_t_ns: np.ndarray, n_frames: int) -> tuple[float, int]:
    """Return (solve-stage us per fix, fixes) of tdoa-kf-trf (scipy TRF) on the first frames."""
    from types import SimpleNamespace

    from workbench.replay.run import replay

    cut = int(frames_t_ns[min(n_frames, len(frames_t_ns) - 1)])
    rx, tx = lg.rx, lg.tx
    part = SimpleNamespace(
        rx=rx[rx["t_ns"] < cut],
        tx=tx[tx["t_ns"] < cut],
        tdoa=None,
        boot=lg.boot,
        truth=lg.truth,
        survey=lg.survey,
    )
    r = replay(part, "tdoa-kf-trf")
    return r.timings_s["solve"] / len(r.estimates) * 1e6, len(r.estimates)


def add_log_arguments(ap: argparse.ArgumentParser) -> None:
    """Add the options of the replayed log: --log or the simulated session (make_log's args)."""
    ap.add_argument("--log", type=Path, help="replay this log instead of simulating one")
    ap.add_argument("--keep", type=Path, help="write the simulated log here (and keep it)")
    ap.add_argument("--method", default="tdoa-kf")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--anchors", type=int, default=8)
    ap.add_argument("--tags", type=int, default=10)
    ap.add_argument("--rate", type=float, default=50.0)


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_log_arguments(ap)
    ap.add_argument("--trf-fixes", type=int, default=500, help="frames for the TRF per-fix figure")
    ap.add_argument("--workers", type=int, default=0,
                    help="solver processes, as uwb-replay --workers (default: one per core)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.log or args.keep or Path(tmp) / "bench.mcap"
        if args.log is None:
            make_log(path, args)
        run(path, args)


def run(path: Path, args: argparse.Namespace) -> None:
    """Replay ``path`` with the method and print the figures, then profile the replay alone."""
    from workbench.logformat.reader import read_log
    from workbench.pipelines.pool import warm
    from workbench.replay.run import replay

    parallel = {"solver": {"workers": args.workers}}
    t0 = time.perf_counter()
    lg = read_log(path, tables={"rx", "tx", "boot", "truth"})
    warm(args.workers)  # as uwb-replay: the solver processes start during the one-core stages
    t1 = time.perf_counter()
    result = replay(lg, args.method, config=parallel)
    t2 = time.perf_counter()
    events = len(lg.rx) + len(lg.tx)
    est = result.estimates
    ok = (est["status"] == "ok").to_numpy()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"log: {path.name}, {events:,} radio events (RX + TX lines), {len(est):,} RANGE frames")
    print(f"method: {args.method}; fixes ok: {ok.sum():,} of {len(est):,}")
    if "err_m" in est:
        err = est["err_m"].to_numpy()[ok]
        print(f"accuracy: RMSE {np.sqrt(np.mean(err**2)):.3f} m, median {np.median(err):.3f} m")
    wall = t2 - t0
    print(
        f"end to end: {wall:.2f} s -> {events / wall:,.0f} radio events/s "
        f"({len(est) / wall:,.0f} fixes/s); replay alone: {events / (t2 - t1):,.0f} events/s"
    )
    stages = {"read_log": t1 - t0, **result.timings_s}
    other = (t2 - t1) - sum(result.timings_s.values())
    print(
        "stages: "
        + ", ".join(f"{k} {v:.2f} s" for k, v in stages.items())
        + f", estimates+truth {other:.2f} s"
    )
    print(f"peak RSS of the replay process: {peak_mb:.0f} MB")
    serial = replay(lg, args.method, config={"solver": {"workers": 1}})
    gn = serial.timings_s["solve"] / len(est) * 1e6
    print(f"solve stage: {result.timings_s['solve']:.2f} s on {args.workers or 'every'} "
          f"core(s), {serial.timings_s['solve']:.2f} s in one process")
    trf, n_trf = trf_us_per_fix(lg, est["t_ns"].to_numpy(), args.trf_fixes)
    print(
        f"solve stage per fix, one process: {args.method} {gn:.1f} us (batched over "
        f"{len(est):,} fixes); "
        f"tdoa-kf-trf (scipy TRF, one call per fix) {trf:.0f} us over its first {n_trf:,} fixes; "
        f"ratio {trf / gn:.0f}x"
    )
    trf_wall = wall - result.timings_s["solve"] + trf * 1e-6 * len(est)
    print(
        f"tdoa-kf-trf on the whole log would take about {trf_wall:.0f} s "
        f"({events / trf_wall:,.0f} radio events/s)"
    )
    prof = cProfile.Profile()
    prof.runcall(replay, lg, args.method, config={"solver": {"workers": 1}})
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(12)
    print("profile of the replay in one process (after read_log), top 12 by own time:")
    print("\n".join(line for line in out.getvalue().splitlines()[6:] if line.strip()))


if __name__ == "__main__":
    main()

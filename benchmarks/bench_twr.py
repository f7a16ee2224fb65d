"""TWR benchmark: microseconds per fix of each solver, and the paper's Table I on the DS-TWR sample.

    .venv/bin/python benchmarks/bench_twr.py [--sample data_samples/paper-twr-calibration.mcap]

Part 1 times the solvers on seeded problems (the paper's room, 3 anchors, 2-D,
5 cm range noise): each scipy solver one fix per call, the closed form and the
batched Levenberg-Marquardt over many fixes per call (and per single call), the
EKF per range. Part 2 reproduces Table I: the sample's ranges are calibrated
against its truth (uwb-calibrate's fit), then each method runs with 3 anchors and
with 2, and the fixes taken while the tag stands still are scored (% within 10
and 15 cm); time per fix is the solve stage's wall time over the fixes made.
Figures are CPU seconds (process time), medians of repeats: the machine is shared
and wall time would measure the neighbours.

With --stream, part 3 alone: a TWR method replayed whole (read_log + replay + estimates
to Parquet) and streamed (uwb-replay --stream: windows, estimates by row group) on a
10-minute and an hour-long log of the TWR hall (8 anchors, 10 tags at 25 exchanges per
second: 2.2 M radio events an hour), each run in a process of its own so that its peak
resident memory is its own; missing logs are simulated into --keep first (the hour takes
about 10 minutes):

    .venv/bin/python benchmarks/bench_twr.py --stream [--keep DIR] [--method twr-ekf]
        [--window-s 30] [--no-whole]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from workbench.logformat.reader import read_log
from workbench.pipelines.calibrate import calibrate
from workbench.pipelines.twr import run_twr, twr_methods
from workbench.pipelines.twr_params import TwrParams, TwrSolver
from workbench.replay.run import estimates_frame, truth_at
from workbench.solvers.twr import Solver, solve, solve_batched, solve_closed_form
from workbench.tracks.twr_ekf import run_ekf

ROOM = np.array([[5.2, 4.3, 0.0], [0.0, 0.0, 0.0], [0.0, 4.3, 0.0]])
PAPER = {  # Table I: (anchors, method) -> (time per fix s, % <= 10 cm, % <= 15 cm)
    (3, "closed"): (2.1e-6, 90, 99.14), (3, "powell"): (3.4e-3, 70, 98.4),
    (3, "bfgs"): (7.2e-4, 70, 98.4), (3, "trf"): (5e-3, 70, 98.11),
    (2, "powell"): (4e-3, 54.13, 94.81), (2, "bfgs"): (6e-4, 20, 36.4),
    (2, "trf"): (2e-3, 30, 51.1),
}


def _problem(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(0.5, 4.7, n), rng.uniform(0.5, 3.8, n)])
    r = np.linalg.norm(p[:, None, :] - ROOM[None, :, :2], axis=2)
    return p, r + rng.normal(0.0, 0.05, r.shape)


def _median_s(fn: Callable[[], object], repeats: int) -> float:
    """Return the median CPU seconds of ``fn`` (CPU, not wall: the machine is shared)."""
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def bench_solvers() -> None:
    """Print microseconds per fix of every solver."""
    _, r = _problem(20_000)
    small = r[:300]
    print("solver                      fixes/call   us per fix")
    rows = [
        ("closed form", 1, lambda: solve_closed_form(ROOM, small[:1], dims=2), 50),
        ("closed form", 20_000, lambda: solve_closed_form(ROOM, r, dims=2), 5),
        ("batched LM", 1, lambda: solve_batched(ROOM, small[:1], dims=2), 50),
        ("batched LM", 300, lambda: solve_batched(ROOM, small, dims=2), 10),
        ("batched LM", 20_000, lambda: solve_batched(ROOM, r, dims=2), 3),
    ]
    for name, n, fn, reps in rows:
        print(f"{name:<27} {n:>10}   {_median_s(fn, reps) / n * 1e6:>10.1f}")
    for s in (Solver.POWELL, Solver.BFGS, Solver.TRF):
        t = _median_s(lambda s=s: solve(ROOM, small[:100], solver=s, dims=2), 3)
        print(f"{s.value + ' (scipy, per fix)':<27} {1:>10}   {t / 100 * 1e6:>10.1f}")
    n = 4000
    t_ns = np.arange(n, dtype=np.int64) * 25_000_000
    idx = np.arange(n) % 3
    t = _median_s(lambda: run_ekf(ROOM, t_ns, idx, r[:n, 0], np.full(n, 0.0025),
                                  np.array([2.0, 2.0, 0.0])), 3)
    print(f"{'EKF (per range)':<27} {1:>10}   {t / n * 1e6:>10.1f}")


def _static(log_, t_ns: np.ndarray, tag: np.ndarray, lag_ns: int) -> np.ndarray:
    """Return which fixes were made while the tag stood still for the last ``lag_ns``."""
    now = truth_at(log_.truth, t_ns, tag)
    before = truth_at(log_.truth, t_ns - lag_ns, tag)
    return np.linalg.norm(now[:, :2] - before[:, :2], axis=1) < 1e-3


def table1(sample: Path) -> None:
    """Print Table I on ``sample``: anchors x method, time per fix, % within 10 and 15 cm."""
    log_ = read_log(sample)
    survey = calibrate(log_, log_.survey).survey
    base = TwrParams(window_ms=350.0)
    print(f"\nTable I on {sample.name} (calibrated on its own truth; static fixes only)")
    print("anchors  method      CPU/fix s   <=10 cm %  <=15 cm %   fixes | paper: time, 10, 15")
    for anchors in (("A1", "A2", "A3"), ("A2", "A3"), ("A1", "A3")):
        for solver in (TwrSolver.CLOSED, TwrSolver.POWELL, TwrSolver.BFGS, TwrSolver.TRF,
                       TwrSolver.BATCHED, TwrSolver.EKF):
            if len(anchors) == 2 and solver in (TwrSolver.CLOSED, TwrSolver.EKF):
                continue
            _row(log_, survey, replace(base, solver=solver, anchors=anchors))


def _row(log_, survey, params: TwrParams) -> None:
    """Print one Table I row: fixes that used every configured anchor, tag standing still."""
    t0 = time.process_time()
    out = run_twr(log_, params, survey)
    cpu_s = time.process_time() - t0
    est = estimates_frame(out, params.solver.value, log_.truth)
    ok = (est["status"] == "ok").to_numpy()
    full = out.fixes.n_meas == len(params.anchors)
    if params.solver is TwrSolver.EKF:
        full = np.ones_like(ok)  # one range per update: every fix counts
    still = _static(log_, out.t_ns, out.tag, int(params.window_ms * 1e6))
    err = est["err_m"].to_numpy()[ok & full & still]
    # CPU of the whole method (ranges, epochs, solve) over the fixes it made; the solve
    # stage alone is the part the paper timed.
    solve_share = out.timings_s["solve"] / sum(out.timings_s.values())
    per_fix = cpu_s * solve_share / max(int(ok.sum()), 1)
    paper = PAPER.get((len(params.anchors), params.solver.value))
    ref = "" if paper is None else f"| {paper[0]:.1e}, {paper[1]:g}, {paper[2]:g}"
    print(f"{'+'.join(params.anchors):<8} {params.solver.value:<12} {per_fix:>10.2e} "
          f"{100 * np.mean(err <= 0.10):>10.1f} {100 * np.mean(err <= 0.15):>10.1f} "
          f"{len(err):>7} {ref}")


def twr_hall_text(duration_s: float, n_anchors: int = 8, n_tags: int = 10,
                  rate_hz: float = 25.0) -> str:
    """Return a DS-TWR scenario: anchors around a 20 x 20 m hall, tags on circles, 2-D."""
    corners = [(0, 0), (20, 0), (20, 20), (0, 20), (10, 0), (20, 10), (10, 20), (0, 10)]
    ids = [f"A{i + 1}" for i in range(n_anchors)]
    lines = ["seed = 1", f"duration_s = {duration_s}", "[survey]", "version = 1",
             'name = "bench-hall"', 'frame = "hall"', "dimensions = 2"]
    for i, name in enumerate(ids):
        x, y = corners[i % len(corners)]
        lines += ["[[survey.node]]", f'id = "{name}"', 'role = "anchor"',
                  f"position_m = [{x}, {y}, 0.0]"]
    lines += ["[protocol]", 'kind = "twr"', f"anchors = {json.dumps(ids)}",
              f"rate_hz = {rate_hz}", "reply_delay_us = 500"]
    for j in range(n_tags):
        lines += ["[[tag]]", f'id = "T{j + 1}"', 'trajectory = "circle"',
                  "center_m = [10.0, 10.0, 0.0]", f"radius_m = {2.0 + 0.5 * j}",
                  f"period_s = {20.0 + j}", f"slot = {j}"]
    return "\n".join(lines) + "\n"


#: One run of part 3 in a process of its own (its figures as one JSON line).
CHILD = Path(__file__).resolve().parent / "replay_child.py"


def _child(mode: str, path: Path, method: str, window_s: float, out: Path) -> dict[str, float]:
    done = subprocess.run([sys.executable, str(CHILD), mode, str(path), method, str(window_s),
                           str(out), "rx,tx"], check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _hall_log(minutes: int, into: Path) -> Path:
    """Return the TWR hall log of ``minutes`` in ``into``, simulated if missing."""
    from workbench.sim.session import run

    out = into / f"twr{minutes}.mcap"
    if not out.exists():
        scenario = out.with_suffix(".toml")
        scenario.write_text(twr_hall_text(60.0 * minutes))
        t0 = time.perf_counter()
        s = run(scenario, out)
        print(f"simulated {s.lines:,} lines in {time.perf_counter() - t0:.0f} s -> {out}")
    return out


def stream_figures(args: argparse.Namespace) -> None:
    """Print part 3: peak RSS and events/s of the whole and the streamed replay."""
    with tempfile.TemporaryDirectory() as tmp:
        into = args.keep or Path(tmp)
        print(f"{args.method}, windows of {args.window_s:g} s; {os.cpu_count()} CPUs")
        for minutes in (10, 60):
            log = _hall_log(minutes, into)
            modes = ("stream",) if args.no_whole else ("stream", "whole")
            for mode in modes:
                load = os.getloadavg()[0]
                r = _child(mode, log, args.method, args.window_s, Path(tmp) / "est.parquet")
                print(f"{minutes:2d} min, {mode:<6}: {r['events']:,.0f} radio events, "
                      f"{r['fixes']:,.0f} fixes in {r['wall_s']:.1f} s = "
                      f"{r['events'] / r['wall_s']:,.0f} events/s; peak RSS "
                      f"{r['peak_mb']:.0f} MB (load average {load:.1f} at the start)",
                      flush=True)


def main() -> None:
    """Run parts 1 and 2 (or part 3 with --stream) and print their figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sample", type=Path, default=Path("data_samples/paper-twr-calibration.mcap"))
    p.add_argument("--stream", action="store_true", help="part 3 only: whole vs streamed")
    p.add_argument("--keep", type=Path, help="part 3: the folder of the hall logs (kept)")
    p.add_argument("--method", default="twr-ekf", help="part 3: the method")
    p.add_argument("--window-s", type=float, default=30.0, help="part 3: the stream's window")
    p.add_argument("--no-whole", action="store_true", help="part 3: the streamed runs only")
    args = p.parse_args()
    if args.stream:
        stream_figures(args)
        return
    bench_solvers()
    if args.sample.exists():
        table1(args.sample)
    else:
        print(f"\n{args.sample} not found: run `make samples` for Table I")
    names = ", ".join(s.name for s in twr_methods())
    print(f"\nmethods: {names}")


if __name__ == "__main__":
    main()

"""Benchmark: the cost of writing a replay's Rerun recording, against the replay itself.

* synthetic (always): a replay-shaped estimates table of --fixes fixes (default 1e5:
  10 tags at 50 Hz, 8 anchors, 7 TDoA pairs per fix, a clock trace per anchor at
  10 Hz, gateway status once a second), in a 2-D and a 3-D survey; prints the seconds
  to write the .rrd, fixes per second and the file size;
* --log PATH (or --simulate SECONDS, which first simulates benchmarks/bench_sim.py's
  8-anchor, 10-tag, 50 Hz hall for that long): replays it with --method, then writes
  the recording, and prints both times and their ratio (issue 5 asks for <= 1).

Run: python benchmarks/bench_rerun.py [--fixes N] [--log LOG.mcap | --simulate 600]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode
from workbench.viewer.sink import log_replay
from workbench.viewer.trace import MethodTrace

T0_NS = 1_735_732_800_000_000_000


@dataclass(frozen=True)
class _Log:
    """The parts of a log the sink reads."""

    survey: Survey
    status: pd.DataFrame


def _survey(n_anchors: int, dims: int) -> Survey:
    """Return anchors on a ring in a 20 x 16 m hall (alternating heights in 3-D) and a sync node."""
    ang = np.linspace(0.0, 2 * np.pi, n_anchors, endpoint=False)
    z = np.where(np.arange(n_anchors) % 2 == 0, 0.5, 3.0) if dims == 3 else np.zeros(n_anchors)
    nodes = [SurveyNode(f"A{i + 1}", Role.ANCHOR, (10 + 9 * np.cos(a), 8 + 7 * np.sin(a), z[i]))
             for i, a in enumerate(ang)]
    return Survey("bench", "hall", dims, (*nodes, SurveyNode("S0", Role.SYNC, (10.0, 8.0, 3.5))))


def synthetic(n_fixes: int, n_tags: int, n_anchors: int, dims: int,
              seed: int = 1) -> tuple[MethodTrace, _Log]:
    """Return a replay-shaped trace of n_fixes fixes and its log (status), built column-wise."""
    rng = np.random.default_rng(seed)
    survey = _survey(n_anchors, dims)
    per = n_fixes // n_tags
    tag, i = np.repeat(np.arange(n_tags), per), np.tile(np.arange(per), n_tags)
    ph = 2 * np.pi * i / 1000 + tag
    truth = np.column_stack([10 + 5 * np.cos(ph), 8 + 4 * np.sin(ph), np.full(len(i), 1.2)])
    xyz = truth + rng.normal(0.0, 0.05, truth.shape)
    status = np.where(rng.random(len(i)) < 0.02, "residual_gate", "ok")
    xyz[status != "ok"] = np.nan
    est = pd.DataFrame({
        "t_ns": T0_NS + i * 20_000_000 + tag * 1_000_000,
        "tag": pd.Categorical([f"T{k + 1}" for k in tag]),
        "seq": i % 256, "method": "tdoa-kf", "x_m": xyz[:, 0], "y_m": xyz[:, 1],
        "z_m": xyz[:, 2] if dims == 3 else np.nan, "cov_xx_m2": 0.003, "cov_xy_m2": 0.001,
        "cov_yy_m2": 0.002, "n_anchors": n_anchors,
        "residual_rms_m": np.abs(rng.normal(0, 0.03, len(i))),
        "status": pd.Categorical(status), "truth_x_m": truth[:, 0], "truth_y_m": truth[:, 1],
        "truth_z_m": truth[:, 2], "err_m": np.linalg.norm(xyz - truth, axis=1)})
    est = est.sort_values("t_ns", kind="stable").reset_index(drop=True)
    trace = MethodTrace("tdoa-kf", est, _clock(rng, per / 50.0, n_anchors),
                        _tdoa(rng, est, survey), None, survey)
    return trace, _Log(survey, _status(per / 50.0, n_anchors))


def _tdoa(rng: np.random.Generator, est: pd.DataFrame, survey: Survey) -> pd.DataFrame:
    """Return per fix the range differences of A1 to every other anchor at the truth, 3 cm noise."""
    pos = survey.positions(survey.anchors)
    if survey.dimensions == 2:
        pos[:, 2] = 0.0
    k = len(pos)
    truth = est[["truth_x_m", "truth_y_m", "truth_z_m"]].to_numpy()
    if survey.dimensions == 2:
        truth = truth * np.array([1.0, 1.0, 0.0])
    fix = np.repeat(np.arange(len(est)), k - 1)
    b = np.tile(np.arange(1, k), len(est))
    p = truth[fix]
    d = np.linalg.norm(p - pos[b], axis=1) - np.linalg.norm(p - pos[0], axis=1)
    names = list(survey.anchors)
    return pd.DataFrame({"fix": fix,
                         "anchor_a": pd.Categorical.from_codes(np.zeros(len(fix), int), names),
                         "anchor_b": pd.Categorical.from_codes(b, names),
                         "ddiff_m": d + rng.normal(0.0, 0.03, len(fix)), "gated": False})


def _clock(rng: np.random.Generator, duration_s: float, n_anchors: int) -> pd.DataFrame:
    """Return a clock trace per anchor at 10 Hz (skew, offset residual, innovation, sigmas)."""
    t = T0_NS + np.arange(0.0, duration_s, 0.1) * 1e9
    n = len(t) * n_anchors
    return pd.DataFrame({
        "t_ns": np.tile(t.astype(np.int64), n_anchors),
        "anchor": pd.Categorical.from_codes(np.repeat(np.arange(n_anchors), len(t)),
                                            [f"A{j + 1}" for j in range(n_anchors)]),
        "t_sync_s": np.tile((t - t[0]) * 1e-9, n_anchors), "skew_ppm": rng.normal(0, 5, n),
        "offset_resid_ns": rng.normal(0, 0.2, n), "innovation_ns": rng.normal(0, 0.3, n),
        "sigma_offset_ns": 0.2, "sigma_skew_ppm": 0.02})


def _status(duration_s: float, n_anchors: int) -> pd.DataFrame:
    """Return cumulative gateway counters once a second for every anchor and the sync node."""
    t = T0_NS + (np.arange(0.0, duration_s, 1.0) * 1e9).astype(np.int64)
    gws = [f"A{j + 1}" for j in range(n_anchors)] + ["S0"]
    return pd.DataFrame({"t_ns": np.repeat(t, len(gws)), "gateway": np.tile(gws, len(t)),
                         "connected": True, "bad_crc": 0, "lseq_gaps": 0, "lines_lost": 0,
                         "reboots": 0, "reconnects": 0})


@dataclass(frozen=True)
class _Cost:
    """Wall and CPU seconds of one step (CPU: all threads of this process, rerun's encoder too)."""

    wall_s: float
    cpu_s: float

    def __str__(self) -> str:
        return f"{self.wall_s:.2f} s wall, {self.cpu_s:.2f} s CPU"


def _timed(fn: Callable[[], object]) -> tuple[object, _Cost]:
    """Return fn() and what it cost."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, _Cost(time.perf_counter() - wall, time.process_time() - cpu)


def _write(results: object, log: object, path: Path, thin: int | None) -> tuple[_Cost, int]:
    """Return (cost, bytes) of writing the recording."""
    _, cost = _timed(lambda: log_replay(results, log, rrd_path=path, thin_hyperbolae_max=thin))
    return cost, path.stat().st_size


def bench_synthetic(args: argparse.Namespace, tmp: Path) -> None:
    """Print the sink's cost on the synthetic tables."""
    for dims in (2, 3):
        trace, log = synthetic(args.fixes, args.tags, args.anchors, dims)
        for thin in (args.thin, None) if args.unthinned else (args.thin,):
            cost, size = _write(trace, log, tmp / f"synthetic{dims}.rrd", thin)
            print(f"synthetic {dims}-D, {len(trace.estimates)} fixes, {args.anchors} anchors, "
                  f"hyperbolae for <= {thin or 'all'} fixes/tag: {cost} "
                  f"({len(trace.estimates) / cost.cpu_s:,.0f} fixes per CPU s), "
                  f"{size / 1e6:.1f} MB")


def bench_log(path: Path, method: str, thin: int, tmp: Path) -> None:
    """Print replay time, recording time and their ratio for a real log."""
    from workbench.logformat.reader import read_log
    from workbench.replay.run import replay

    log, read = _timed(lambda: read_log(path))
    result, rep = _timed(lambda: replay(log, method))
    cost, size = _write(result, log, tmp / "replay.rrd", thin)
    n = len(result.estimates)  # type: ignore[attr-defined]
    print(f"log {path.name}: read {read}; replay {method} ({n} fixes) {rep}; "
          f"rerun {cost}, {size / 1e6:.1f} MB")
    print(f"rerun / replay: {cost.wall_s / rep.wall_s:.2f} wall, {cost.cpu_s / rep.cpu_s:.2f} CPU; "
          f"rerun / (read + replay): {cost.cpu_s / (read.cpu_s + rep.cpu_s):.2f} CPU")


def simulate(duration_s: float, out: Path) -> Path:
    """Return ``out`` after simulating benchmarks/bench_sim.py's hall for ``duration_s``."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_sim import scenario_text

    from workbench.sim.scenario import parse_scenario
    from workbench.sim.session import deliver_world, write_log
    from workbench.sim.world import simulate as run_world

    world = run_world(parse_scenario(scenario_text(duration_s, 8, 10, 50.0), "bench"))
    write_log(out, world, deliver_world(world))
    return out


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fixes", type=int, default=100_000)
    ap.add_argument("--tags", type=int, default=10)
    ap.add_argument("--anchors", type=int, default=8)
    ap.add_argument("--thin", type=int, default=2000, help="--thin-hyperbolae of the sink")
    ap.add_argument("--unthinned", action="store_true", help="also write every fix's hyperbolae")
    ap.add_argument("--log", type=Path, help="also replay this log and compare")
    ap.add_argument("--simulate", type=float, metavar="SECONDS", help="simulate the hall log first")
    ap.add_argument("--method", default="tdoa-kf")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        bench_synthetic(args, tmp)
        log_path = args.log
        if args.simulate:
            start = time.perf_counter()
            log_path = simulate(args.simulate, tmp / "hall.mcap")
            took = time.perf_counter() - start
            print(f"simulated {args.simulate:g} s of the hall in {took:.1f} s")
        if log_path is not None:
            bench_log(log_path, args.method, args.thin, tmp)


if __name__ == "__main__":
    main()

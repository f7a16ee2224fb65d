"""Track benchmark: TDoA measurements per second through the EKF, and the track methods' RMSE
against their snapshot counterparts on moving-tag sessions.

    .venv/bin/python benchmarks/bench_track.py [--quick]

Part 1 runs the lockstep EKF (workbench/tracks/tdoa_ekf.py) over seeded streams of single
TDoA samples (6 anchors, 400 Hz per tag, 0.1 m noise, 2 % wrap outliers) for 1, 10 and 50
tags at once and prints measurements per CPU second (process time; the machine is shared),
for the numpy lockstep loop and the compiled one (workbench/tracks/kernel.py), and the
first call's wall time in a fresh process, with numba compiling and with its cache; then the
raw pipeline's frames of the bundled drone flight (the epochs tdoa-track hands to the EKF,
each frame's reference pairs whitened and updated one scalar at a time) through both loops,
in pair measurements per CPU second, and the IMM over the same frames (both loops).
Part 2 replays the bundled drone flight and the two scenarios of benchmarks/scenarios
(simulated here into a temporary directory) with tdoa-kf / tdoa-track and tdoa-rts /
tdoa-smooth. RMSE is printed over the frames both methods of a pair fixed ("common": a
snapshot method cannot fix a frame with too few anchors, a track reports every frame) and
over every row of the track; the ratio is the common one. Part 3: the final fix of the
static Crazyflie recording (log05) with tdoa-meas-track. ``--sensitivity``: instead, the six
ratios and log05's final fix for the process-noise settings of SENSITIVITY (fixed levels,
and the adaptive level's nominal psd, memory and bounds).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from workbench.importers.crazyflie import import_crazyflie
from workbench.logformat.reader import read_log
from workbench.pipelines import tdoa_track
from workbench.pipelines.registry import LogTables
from workbench.replay.run import replay
from workbench.sim.scenario import load_scenario
from workbench.sim.session import deliver_world, write_log
from workbench.sim.world import simulate
from workbench.tracks.motion import MotionModel
from workbench.tracks.tdoa_ekf import FrameEpochs, PairEpochs, Snapshots, TrackResult, run_track

ROOT = Path(__file__).resolve().parent.parent
ANCHORS = np.array([[0, 0, 0.3], [12, 0, 3.5], [12, 10, 0.3], [0, 10, 3.5], [6, 0, 2],
                    [6, 10, 2.0]])
PAIRS = (("tdoa-kf", "tdoa-track", 0.8), ("tdoa-rts", "tdoa-smooth", 0.6))
VARIANTS = {"defaults": None,
            "level-flight": ROOT / "benchmarks" / "variants" / "level-flight.toml",
            "rts-smoother": ROOT / "benchmarks" / "variants" / "rts-smoother.toml"}
#: [track] settings of the sensitivity table (label, keys); the defaults are psd 10,
#: adapt_tau_s 0.5, adapt_min 0.2, adapt_max 5.
SENSITIVITY: tuple[tuple[str, dict[str, float]], ...] = (
    ("fixed psd 2", {"psd": 2.0, "adapt_tau_s": 0.0}),
    ("fixed psd 5 (before)", {"psd": 5.0, "adapt_tau_s": 0.0}),
    ("fixed psd 10", {"psd": 10.0, "adapt_tau_s": 0.0}),
    ("fixed psd 20", {"psd": 20.0, "adapt_tau_s": 0.0}),
    ("adaptive psd 5", {"psd": 5.0}),
    ("adaptive psd 7", {"psd": 7.0}),
    ("adaptive (defaults)", {}),
    ("adaptive psd 14", {"psd": 14.0}),
    ("adaptive psd 20", {"psd": 20.0}),
    ("adaptive tau 0.25 s", {"adapt_tau_s": 0.25}),
    ("adaptive tau 1 s", {"adapt_tau_s": 1.0}),
    ("adaptive tau 2 s", {"adapt_tau_s": 2.0}),
    ("adaptive [0.1, 10]", {"adapt_min": 0.1, "adapt_max": 10.0}),
    ("adaptive [1, 5] (up only)", {"adapt_min": 1.0}),
)


def _stream(tags: int, n: int, seed: int = 1) -> tuple[PairEpochs, Snapshots]:
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(n) / 400.0, (tags, 1))
    phase = rng.uniform(0, 6, (tags, 1))
    w = 2 * np.pi / 10.0
    truth = np.stack([6 + 3 * np.cos(w * t + phase), 5 + 3 * np.sin(w * t + phase),
                      1.5 + 0.5 * np.sin(t)], -1)
    a = rng.integers(0, 6, (tags, n))
    b = (a + rng.integers(1, 6, (tags, n))) % 6
    z = (np.linalg.norm(truth - ANCHORS[b], axis=-1) - np.linalg.norm(truth - ANCHORS[a], axis=-1)
         + 0.1 * rng.standard_normal((tags, n)))
    bad = rng.random((tags, n)) < 0.02
    z[bad] += rng.uniform(20, 60, bad.sum())
    return (PairEpochs(t, a, b, z, np.full((tags, n), 0.01)),
            Snapshots(t[:, :1], truth[:, :1], np.full((tags, 1), 0.05)))


_FIRST_CALL = (
    "import time, sys; sys.path.insert(0, {here!r}); import numba; "
    "from bench_track import _stream, ANCHORS; from workbench.tracks.tdoa_ekf import run_track; "
    "e, s = _stream(1, 10); t = time.perf_counter(); run_track(ANCHORS, e, s); "
    "print(time.perf_counter() - t)")


def first_call() -> None:
    """Print the wall time of a fresh process's first compiled track: cold and cached."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        code = _FIRST_CALL.format(here=str(ROOT / "benchmarks"))
        cold, warm = (float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                           capture_output=True, text=True).stdout)
                      for _ in range(2))
    print(f"first call in a fresh process (wall s, after the imports): {cold:.1f} compiling, "
          f"{warm:.2f} from numba's cache")


def throughput(quick: bool) -> None:
    print("EKF throughput (CV, 3-D, one logged sample per epoch, lockstep over tags)")
    print(f"{'loop':<9} {'tags':>5} {'measurements':>13} {'CPU s':>7} {'meas/s':>9}")
    run_track(ANCHORS, *_stream(1, 10), dims=3)  # compile (or load) before timing
    for compiled in (False, True):
        for tags in (1, 10, 50):
            n = (1000 if quick else 4000) * (10 if compiled and tags == 1 else 1)
            epochs, snaps = _stream(tags, n)
            start = time.process_time()
            run_track(ANCHORS, epochs, snaps, dims=3, compiled=compiled)
            cpu = time.process_time() - start
            print(f"{'compiled' if compiled else 'numpy':<9} {tags:>5} {tags * n:>13} "
                  f"{cpu:>7.2f} {tags * n / cpu:>9.0f}")
    first_call()
    frame_throughput()


def _drone_frames() -> list[tuple[np.ndarray, FrameEpochs, Snapshots, dict[str, object]]]:
    """Return the (anchors, frames, snapshots, arguments) tdoa-track hands to run_track on the
    bundled drone flight, captured by wrapping the pipeline's run_track."""
    calls: list[tuple[np.ndarray, FrameEpochs, Snapshots, dict[str, object]]] = []

    def capture(anchors: np.ndarray, epochs: FrameEpochs, snaps: Snapshots,
                **kw: object) -> TrackResult:
        calls.append((anchors, epochs, snaps, kw))
        return run_track(anchors, epochs, snaps, **kw)  # type: ignore[arg-type]

    tdoa_track.run_track = capture  # type: ignore[assignment]
    try:
        replay(read_log(ROOT / "data_samples" / "drone-flight.mcap"), "tdoa-track")
    finally:
        tdoa_track.run_track = run_track
    return calls


def frame_throughput() -> None:
    calls = _drone_frames()
    print("\nFrames of the drone flight (tdoa-track's epochs; pairs: the reference-pair slots, "
          "late anchors' included)")
    print(f"{'loop':<9} {'tags':>5} {'frames':>7} {'pairs':>7} {'CPU s':>7} {'meas/s':>9} "
          f"{'frames/s':>9}   (CPU s per run; compiled: the mean of 50 runs)")
    for label, compiled in (("numpy", False), ("compiled", True), ("imm-numpy", False),
                            ("imm-comp", True)):
        for anchors, epochs, snaps, kw in calls:
            kw = {**kw, "compiled": compiled}
            if label.startswith("imm"):  # the IMM with the pipeline's other settings
                kw["cfg"] = replace(kw["cfg"], model=MotionModel.IMM)  # type: ignore[type-var]
            repeat = 50 if compiled else 1
            start = time.process_time()
            for _ in range(repeat):
                res = run_track(anchors, epochs, snaps, **kw)  # type: ignore[arg-type]
            cpu = (time.process_time() - start) / repeat
            pairs = int((res.pair_a >= 0).sum())
            frames = int(res.live.sum())
            print(f"{label:<9} {len(epochs.t_s):>5} {frames:>7} "
                  f"{pairs:>7} {cpu:>7.2f} {pairs / cpu:>9.0f} {frames / cpu:>9.0f}")


def _sessions(tmp: Path, quick: bool) -> dict[str, Path]:
    out = {"drone-flight": ROOT / "data_samples" / "drone-flight.mcap"}
    if quick:
        return out
    for toml in sorted((ROOT / "benchmarks" / "scenarios").glob("*.toml")):
        path = tmp / f"{toml.stem}.mcap"
        world = simulate(load_scenario(toml))
        write_log(path, world, deliver_world(world))
        out[toml.stem] = path
    return out


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err**2)))


def accuracy(tmp: Path, quick: bool) -> None:
    sessions = _sessions(tmp, quick)
    for variant, config in VARIANTS.items():
        print(f"\nRMSE (m) on moving-tag sessions, [track] {variant}; ratio over the frames both "
              "methods fixed")
        print(f"{'session':<14} {'snapshot':<9} {'common':>7} {'track':<12} {'common':>7} "
              f"{'all rows':>8} {'ratio':>6} {'target':>7}")
        for name, path in sessions.items():
            _accuracy_rows(name, read_log(path), config)


def _accuracy_rows(name: str, log: LogTables, config: Path | None) -> None:
    for snap_m, track_m, target in PAIRS:
        a, b = replay(log, snap_m).estimates, replay(log, track_m, config=config).estimates
        both = (a["status"] == "ok").to_numpy() & (b["status"] == "ok").to_numpy()
        ra, rb = _rmse(a["err_m"].to_numpy()[both]), _rmse(b["err_m"].to_numpy()[both])
        rall = _rmse(b["err_m"].to_numpy()[(b["status"] == "ok").to_numpy()])
        mark = "met" if rb / ra <= target else "NOT met"
        print(f"{name:<14} {snap_m:<9} {ra:>7.3f} {track_m:<12} {rb:>7.3f} {rall:>8.3f} "
              f"{rb / ra:>6.2f} {'<= ' + str(target):>7} {mark}")


def _ratio(log: LogTables, snap: str, track: str, config: dict[str, object] | None) -> float:
    a, b = replay(log, snap).estimates, replay(log, track, config=config).estimates
    both = (a["status"] == "ok").to_numpy() & (b["status"] == "ok").to_numpy()
    return _rmse(b["err_m"].to_numpy()[both]) / _rmse(a["err_m"].to_numpy()[both])


def _log05(tmp: Path) -> LogTables:
    data = ROOT / "data_samples" / "real" / "crazyflie-log05"
    path = tmp / "cf05.mcap"
    import_crazyflie(data / "log05", data / "anchor_positions.yaml", path)
    return read_log(path)


def sensitivity(tmp: Path) -> None:
    """Print the ratios (track / snapshot, common frames) and log05's final fix per setting."""
    logs = {name: read_log(path) for name, path in _sessions(tmp, False).items()}
    cf05 = _log05(tmp)
    print("ratios track / snapshot (tdoa-track / tdoa-kf, tdoa-smooth / tdoa-rts), targets "
          "0.8 and 0.6; log05: tdoa-meas-track's final fix, m from the origin (<= 0.30)")
    print(f"{'[track]':<27}" + "".join(f"{n[:12] + ' kf':>16}{'rts':>6}" for n in logs)
          + f"{'log05':>7}")
    for label, keys in SENSITIVITY:
        cfg = {"track": keys}
        cells = [_ratio(log, s, t, cfg) for log in logs.values() for s, t, _ in PAIRS]
        e = replay(cf05, "tdoa-meas-track", config=cfg).estimates
        final = e.loc[e["status"] == "ok", ["x_m", "y_m", "z_m"]].to_numpy()[-1]
        row = "".join(f"{c:>16.3f}" if i % 2 == 0 else f"{c:>6.3f}" for i, c in enumerate(cells))
        print(f"{label:<27}{row}{np.linalg.norm(final):>7.3f}", flush=True)


def static_log05(tmp: Path) -> None:
    log = _log05(tmp)
    for method, variant in (("tdoa-meas", "defaults"), ("tdoa-meas-track", "defaults"),
                            ("tdoa-meas-smooth", "defaults"), ("tdoa-meas-smooth", "rts-smoother"),
                            ("tdoa-meas-track", "level-flight")):
        e = replay(log, method, config=VARIANTS[variant]).estimates
        e = e[e["status"] == "ok"]
        xyz = e[["x_m", "y_m", "z_m"]].to_numpy()
        final, last_s = xyz[-1], xyz[(e["t_ns"] >= e["t_ns"].max() - 2e9).to_numpy()].mean(0)
        print(f"log05 {method:<17} {variant:<13} final fix ({final[0]:.3f}, {final[1]:.3f}, "
              f"{final[2]:.3f}) m, {np.linalg.norm(final):.3f} m from the origin (target <= "
              f"0.30); mean of the last 2 s {np.linalg.norm(last_s):.3f} m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short streams, bundled log only")
    parser.add_argument("--sensitivity", action="store_true",
                        help="only the process-noise sensitivity table")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    if args.sensitivity:
        with tempfile.TemporaryDirectory() as tmp:
            sensitivity(Path(tmp))
        return
    throughput(args.quick)
    with tempfile.TemporaryDirectory() as tmp:
        accuracy(Path(tmp), args.quick)
        print()
        static_log05(Path(tmp))


if __name__ == "__main__":
    main()

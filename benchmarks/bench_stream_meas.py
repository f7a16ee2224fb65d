"""Benchmark a measurement-layer method streamed and replayed whole: samples/s, peak RSS.

    .venv/bin/python benchmarks/bench_stream_meas.py [--minutes 10 60] [--dir DIR]
        [--method tdoa-meas-track] [--window-s 30]

The logs are imported Crazyflie flights: the seeded synthetic flight of
tests/support/crazyflie_synth.py (TDoA3, random anchor pairs at 400 Hz with 5 cm noise,
1 kHz IMU, pose, flow, barometer; a figure of eight at about 0.5 m/s) written as a uSD
event log and imported with ``import_crazyflie`` (docs/importing.md), one per length,
kept in ``--dir`` (made when missing). Each replay runs in a process of its own, so that
its peak resident memory (ru_maxrss) is its own: ``replay_stream`` writing the estimates
to Parquet by row group, and ``read_log`` + ``replay`` (the whole log) writing them too.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: One replay in a process of its own (its figures as one JSON line).
CHILD = ROOT / "benchmarks" / "replay_child.py"

MAKE = """
import sys
sys.path.insert(0, sys.argv[1])
from benchmarks.bench_stream_meas import write_log
write_log(float(sys.argv[2]), sys.argv[3])
"""


def make_log(minutes: float, out: Path) -> Path:
    """Return ``out``, an imported synthetic Crazyflie flight of ``minutes``, made if missing
    in a process of its own (the flight's arrays are GBs for an hour)."""
    if not out.exists():
        subprocess.run([sys.executable, "-c", MAKE, str(ROOT), str(minutes), str(out)],
                       check=True, cwd=ROOT)
    return out


def write_log(minutes: float, out: str | Path) -> None:
    """Write the imported synthetic Crazyflie flight of ``minutes`` to ``out``."""
    out = Path(out)
    sys.path.insert(0, str(ROOT))
    from tests.support import crazyflie_synth as cs
    from workbench.importers.crazyflie import import_crazyflie

    streams = cs.make_flight(1, duration_s=minutes * 60, mode="tdoa3", extra=False)
    usd, anchors = out.with_suffix(".usd"), out.with_suffix(".yaml")
    usd.write_bytes(cs.usd_bytes(streams))
    anchors.write_text(cs.anchors_yaml())
    del streams
    import_crazyflie(usd, anchors, out)
    usd.unlink()


def run(log: Path, method: str, mode: str, window_s: float) -> dict[str, float]:
    """Return the figures of one replay in a process of its own."""
    out = log.with_name(f"{log.stem}-{mode}.parquet")
    done = subprocess.run([sys.executable, str(CHILD), mode, str(log), method, str(window_s),
                           str(out), "tdoa"], capture_output=True, text=True, cwd=ROOT)
    if done.returncode:
        sys.exit(f"error: the {mode} replay of {log} failed:\n{done.stderr}")
    figures = dict(json.loads(done.stdout.strip().splitlines()[-1]))
    figures["samples"] = figures["events"]
    return figures


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[10.0, 60.0])
    ap.add_argument("--dir", type=Path, default=Path("/tmp/bench-meas"))
    ap.add_argument("--method", default="tdoa-meas-track")
    ap.add_argument("--window-s", type=float, default=30.0)
    ap.add_argument("--modes", nargs="+", default=["stream", "whole"])
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    args.dir.mkdir(parents=True, exist_ok=True)
    print(f"{'log':>8} {'mode':<7} {'samples':>9} {'ok':>8} {'wall s':>7} "
          f"{'samples/s':>10} {'peak RSS MB':>12}")
    for minutes in args.minutes:
        t = time.perf_counter()
        log = make_log(minutes, args.dir / f"cf-{minutes:g}min.mcap")
        made = time.perf_counter() - t
        if made > 1:
            print(f"(made {log} in {made:.0f} s, {log.stat().st_size / 1e6:.0f} MB)")
        for mode in args.modes:
            r = run(log, args.method, mode, args.window_s)
            print(f"{minutes:>5g} min {mode:<7} {r['samples']:>9.0f} {r['ok']:>8.0f} "
                  f"{r['wall_s']:>7.1f} {r['samples'] / r['wall_s']:>10.0f} "
                  f"{r['peak_mb']:>12.0f}", flush=True)


if __name__ == "__main__":
    main()

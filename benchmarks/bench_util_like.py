"""UTIL-like synthetic flight: tdoa-meas, tdoa-meas-track and tdoa-meas-smooth against truth.

    .venv/bin/python benchmarks/bench_util_like.py [--seeds N]

The seeded flight of tests/support/util_like_synth.py (built like the UTIL dataset's: 8
anchors in an 8 x 8 x 3 m room, a drone on a climbing figure of eight at up to 1.5 m/s,
400 Hz random pairs with 0.12 m noise, NLOS and gross outliers). The samples go through
the methods' pipeline functions with their registered defaults (and the level-flight
track variant) and are scored on the truth at each output row. UTIL's targets, for
reference: tdoa-meas-smooth <= 0.24 m, tdoa-meas-track <= 0.29 m.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
import warnings
from dataclasses import replace
from pathlib import Path

# The synthetic flight lives with the tests; the benchmark runs from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support.util_like_synth import score, session  # noqa: E402
from workbench.pipelines.meas_stream import run_meas_track  # noqa: E402
from workbench.pipelines.registry import get_method  # noqa: E402
from workbench.pipelines.tdoa_meas import run_measurements  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="sessions to simulate")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    variant = tomllib.loads((ROOT / "benchmarks" / "variants" / "level-flight.toml").read_text())
    print(f"{'seed':>4} {'method':<17} {'track':<13} {'RMSE':>6} {'x-y':>6} {'z':>6}  (m)")
    for seed in range(args.seeds):
        tdoa, survey, t_s, truth = session(seed)
        snap_cfg = get_method("tdoa-meas").config
        snap = run_measurements(tdoa, survey, snap_cfg)
        rows = [("tdoa-meas", "", snap)]
        for name in ("tdoa-meas-track", "tdoa-meas-smooth"):
            cfg = get_method(name).config
            rows.append((name, "defaults", run_meas_track(tdoa, survey, cfg)))
            level = replace(cfg, track=replace(cfg.track, **variant["track"]))
            rows.append((name, "level-flight", run_meas_track(tdoa, survey, level)))
        for name, label, out in rows:
            r, xy, z = score(out.t_ns, out.fixes.xyz_m, out.fixes.ok, t_s, truth)
            print(f"{seed:>4} {name:<17} {label:<13} {r:>6.3f} {xy:>6.3f} {z:>6.3f}")


if __name__ == "__main__":
    main()

"""Write a synthetic UTIL-like Crazyflie flight in every format the importers read.

    .venv/bin/python tools/synth_flight.py DIR [--seconds 68] [--seed 1] [--sigma 0.05]

DIR gets ``flight`` (a uSD event log), ``flight.csv`` (the UTIL CSV of the same
flight), ``anchor_const_survey.txt`` (a UTIL survey text), ``anchor_const.npz`` (its
numpy twin) and ``anchor_positions.yaml`` (Bitcraze's anchor file), from the seeded
flight of tests/support/crazyflie_synth.py: a figure-eight among eight anchors, 400 Hz
TDoA2 with ``--sigma`` metres of noise on the antenna, which sits at the UTIL
quadrotor's lever arm. docs/importing.md uses it for its worked examples.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# The synthetic flight lives with the tests; the tool runs from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support import crazyflie_synth as cs  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--seconds", type=float, default=68.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sigma", type=float, default=0.05, help="TDoA noise, metres")
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    streams = cs.make_flight(args.seed, duration_s=args.seconds, sigma_m=args.sigma,
                             extra=False)
    (args.dir / "flight").write_bytes(cs.usd_bytes(streams))
    (args.dir / "flight.csv").write_bytes(cs.util_csv(streams))
    (args.dir / "anchor_const_survey.txt").write_text(cs.util_survey_text())
    (args.dir / "anchor_positions.yaml").write_text(cs.anchors_yaml())
    pos = np.array([cs.ANCHORS_M[i] for i in sorted(cs.ANCHORS_M)])
    np.savez(args.dir / "anchor_const.npz", an_pos=pos, an_quat=np.tile([1.0, 0, 0, 0], (8, 1)))
    print(f"wrote {args.dir}: flight, flight.csv, anchor_const_survey.txt, anchor_const.npz, "
          "anchor_positions.yaml")


if __name__ == "__main__":
    main()

"""A UTIL-like synthetic flight: a seeded ``tdoa`` table with known truth, and its score.

A flight built like the UTIL dataset's (Crazyflie, Loco Positioning, TDoA2/3): 8 anchors in
3-D at the corners of an 8 x 8 x 3 m room (low and high, alternating), a drone that takes
off, flies a figure of eight at up to 1.5 m/s while climbing and sinking, and lands; one
TDoA sample of a random anchor pair every 2.5 ms (400 Hz) with 0.12 m noise, 3 % of
samples with a positive NLOS bias (exponential, mean 0.4 m) on the second anchor's path,
0.3 % gross outliers (uniform +-3 m) and logged var_m2 = 0.12^2.

Used by tests/workbench/pipelines/test_util_like.py and benchmarks/bench_util_like.py.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode

RATE_HZ, SIGMA_M, NLOS_P, GROSS_P, DURATION_S = 400.0, 0.12, 0.03, 0.003, 90.0
ANCHORS = np.array([[x, y, z] for (x, y), z in zip(
    [(0, 0), (8, 0), (8, 8), (0, 8), (0, 0), (8, 0), (8, 8), (0, 8)],
    [0.2, 2.8, 0.2, 2.8, 2.8, 0.2, 2.8, 0.2])], dtype=float)


def flight(t_s: np.ndarray) -> np.ndarray:
    """Return (n, 3) the drone's position: take-off, a climbing figure of eight, landing."""
    up = np.clip(t_s / 5.0, 0, 1) * np.clip((DURATION_S - t_s) / 5.0, 0, 1)
    w = 2 * np.pi / 20.0  # figure of eight: peak ~1.5 m/s
    x = 4.0 + 2.6 * np.sin(w * t_s) * up
    y = 4.0 + 2.2 * np.sin(2 * w * t_s) * up
    z = 0.1 + up * (1.3 + 0.6 * np.sin(2 * np.pi * t_s / 15.0))
    return np.stack([x, y, z], -1)


def session(seed: int) -> tuple[pd.DataFrame, Survey, np.ndarray, np.ndarray]:
    """Return (tdoa table, survey, truth times s, truth (n, 3))."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, DURATION_S, 1 / RATE_HZ) + rng.uniform(0, 1e-4, int(DURATION_S * RATE_HZ))
    p = flight(t)
    a = rng.integers(0, 8, len(t))
    b = (a + rng.integers(1, 8, len(t))) % 8
    z = (np.linalg.norm(p - ANCHORS[b], axis=1) - np.linalg.norm(p - ANCHORS[a], axis=1)
         + SIGMA_M * rng.standard_normal(len(t)))
    nlos = rng.random(len(t)) < NLOS_P
    z[nlos] += rng.exponential(0.4, nlos.sum())
    gross = rng.random(len(t)) < GROSS_P
    z[gross] += rng.uniform(-3, 3, gross.sum())
    names = [f"A{i}" for i in range(8)]
    tdoa = pd.DataFrame({"t_ns": np.round(t * 1e9).astype(np.int64), "tag": "cf",
                         "anchor_a": np.array(names)[a], "anchor_b": np.array(names)[b],
                         "ddiff_m": z, "var_m2": SIGMA_M**2})
    survey = Survey("util-like", "room", 3, tuple(
        SurveyNode(n, Role.ANCHOR, tuple(map(float, q))) for n, q in zip(names, ANCHORS)))
    return tdoa, survey, t, p


def score(t_ns: np.ndarray, xyz: np.ndarray, ok: np.ndarray, t_s: np.ndarray,
          truth: np.ndarray) -> tuple[float, float, float]:
    """Return (RMSE, x-y RMSE, z RMSE) in m over the ok rows after take-off."""
    tt = t_ns * 1e-9
    keep = ok & (tt > 5.0) & (tt < DURATION_S - 5.0)
    ref = np.stack([np.interp(tt[keep], t_s, truth[:, i]) for i in range(3)], -1)
    e = xyz[keep] - ref
    return (float(np.sqrt((e**2).sum(1).mean())), float(np.sqrt((e[:, :2] ** 2).sum(1).mean())),
            float(np.sqrt((e[:, 2] ** 2).mean())))

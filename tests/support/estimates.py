"""Seeded estimates tables, built by the replay's own ``estimates_frame``.

Positions are random in a 20 m x 10 m x 3 m room, covariances random symmetric positive
definite, and about one fix in six is rejected (NaN position and covariance, a rejection
status), as a solver leaves it. Tags cycle through ``tags``; times step 20 ms per row.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.pipelines.output import PipelineOutput
from workbench.replay.run import estimates_frame
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus

T0_NS = 1_766_000_000_000_000_000


def seeded_output(
    n: int,
    *,
    dims: int = 3,
    tags: tuple[str, ...] = ("T1", "T2", "T3"),
    velocity: bool = False,
    seed: int = 0,
) -> PipelineOutput:
    """Return a PipelineOutput of ``n`` fixes drawn from ``seed`` (see the module doc)."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [20, 10, 3], size=(n, 3))
    a = rng.normal(0, 0.1, size=(n, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 1e-4 * np.eye(3)
    status = np.full(n, FixStatus.OK.value, dtype=STATUS_DTYPE)
    rejected = rng.random(n) < 1 / 6
    status[rejected] = FixStatus.RESIDUAL_GATE.value
    xyz[rejected] = np.nan
    cov[rejected] = np.nan
    if dims == 2:
        xyz[:, 2] = np.nan
        cov[:, 2, :] = cov[:, :, 2] = np.nan
    fixes = FixBatch(xyz, cov, rng.uniform(0.01, 0.2, n), np.full(n, 5), status)
    vel = rng.normal(0, 1, size=(n, 3)) if velocity else None
    if vel is not None and dims == 2:
        vel[:, 2] = np.nan
    return PipelineOutput(
        dims=dims,
        t_ns=T0_NS + 20_000_000 * np.arange(n, dtype=np.int64),
        tag=np.array([tags[i % len(tags)] for i in range(n)]),
        seq=np.arange(n, dtype=np.int64) // len(tags) % 256,
        fixes=fixes,
        n_anchors=np.where(rejected, 3, 6),
        measurements=pd.DataFrame(),
        clock_traces=pd.DataFrame(),
        counts={},
        velocity_mps=vel,
    )


def seeded_estimates(
    n: int,
    *,
    dims: int = 3,
    method: str = "tdoa-kf",
    tags: tuple[str, ...] = ("T1", "T2", "T3"),
    velocity: bool = False,
    seed: int = 0,
) -> pd.DataFrame:
    """Return the estimates table of ``seeded_output`` (the replay's columns, no truth)."""
    out = seeded_output(n, dims=dims, tags=tags, velocity=velocity, seed=seed)
    return estimates_frame(out, method, None)

"""Solver stage: TDoA batches -> FixBatch, in chunks (for progress), with the configured solver."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from workbench.pipelines.config import GateParams, SolverKind, SolverParams, StartPoint
from workbench.pipelines.measurements import TdoaBatch
from workbench.pipelines.output import concat_fixes
from workbench.solvers import FixBatch, solve_tdoa, solve_tdoa_chan

#: progress(stage, done, total)
Progress = Callable[[str, int, int], None]


def solve_chan(
    anchors_m: np.ndarray,
    dims: int,
    toa_m: np.ndarray,
    sigma_m: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    variant: str = "two-step",
) -> FixBatch:
    """Return Chan & Ho fixes of arrivals ``toa_m`` (n, K) metres (NaN: not used)."""
    safe_sigma = np.where(np.isfinite(toa_m), sigma_m, 1.0)
    return solve_tdoa_chan(anchors_m, toa_m, dims=dims, sigma_m=safe_sigma, bounds=bounds,
                           variant=variant)


def _solve_chunk(
    anchors_m: np.ndarray,
    dims: int,
    batch: TdoaBatch,
    toa_m: np.ndarray,
    toa_sigma_m: np.ndarray,
    params: SolverParams,
    gating: GateParams,
    bounds: tuple[np.ndarray, np.ndarray] | None,
) -> FixBatch:
    """Return the fixes of one chunk of frames with the configured solver."""
    chan = None
    if params.kind is SolverKind.CHAN or params.start is StartPoint.CHAN:
        chan = solve_chan(anchors_m, dims, toa_m, toa_sigma_m, bounds, params.chan_variant.value)
        if params.kind is SolverKind.CHAN:
            return chan
    return solve_tdoa(
        anchors_m,
        batch.pair_a,
        batch.pair_b,
        batch.ddiff_m,
        dims=dims,
        sigma_m=batch.sigma_m,
        cov_meas=batch.cov_m2,
        x0=None if chan is None else chan.xyz_m,
        method=params.kind.value,
        loss=params.loss.value,
        f_scale_m=params.f_scale_m,
        max_iter=params.max_iter,
        bounds=bounds,
        residual_gate_sigma=gating.residual_sigma or None,
    )


def solve_fixes(
    anchors_m: np.ndarray,
    dims: int,
    batch: TdoaBatch,
    toa_m: np.ndarray,
    toa_sigma_m: np.ndarray,
    params: SolverParams,
    gating: GateParams,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    progress: Progress | None = None,
    rows: np.ndarray | None = None,
) -> FixBatch:
    """Return the fixes of the frames ``rows`` of ``batch`` (default: all), in chunks.

    Chan solves the arrivals ``toa_m`` (n, K) m with ``toa_sigma_m`` (n, K); TRF and GN
    the batch's pairs.
    """
    todo = np.arange(len(batch.pair_a)) if rows is None else rows
    parts: list[FixBatch] = []
    for start in range(0, len(todo), params.chunk):
        idx = todo[start : start + params.chunk]
        parts.append(
            _solve_chunk(
                anchors_m,
                dims,
                batch.rows(idx),
                toa_m[idx],
                toa_sigma_m[idx],
                params,
                gating,
                bounds,
            )
        )
        if progress is not None:
            progress("solve", start + len(idx), len(todo))
    return concat_fixes(parts)


def predicted_ddiff_m(
    anchors_m: np.ndarray, dims: int, xyz_m: np.ndarray, pair_a: np.ndarray, pair_b: np.ndarray
) -> np.ndarray:
    """Return (n, P) |p - b| - |p - a| at the fixes ``xyz_m`` (n, 3) (NaN: unsolved, padding)."""
    anchors = np.asarray(anchors_m, dtype=float)[:, :dims]
    p = xyz_m[:, None, :dims]
    da = np.linalg.norm(p - anchors[np.maximum(pair_a, 0)], axis=2)
    db = np.linalg.norm(p - anchors[np.maximum(pair_b, 0)], axis=2)
    return np.where((pair_a >= 0) & (pair_b >= 0), db - da, np.nan)

"""Property: on well-conditioned 2-D and 3-D geometries Chan & Ho is never far worse than
Gauss-Newton started at the truth (error <= 3x Gauss-Newton's + 1 cm), at DW1000 noise."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from workbench.solvers.chan import solve_tdoa_chan
from workbench.solvers.tdoa import solve_tdoa

SIGMA_M = 0.045  # 150 ps per arrival (RADIO.md)
ROOM = (np.array([-2.0, -2.0, -2.0]), np.array([12.0, 12.0, 6.0]))


def _geometry(rng: np.random.Generator, dims: int, k: int) -> np.ndarray:
    """Return (K, 3) anchors round a 10 m room (angles jittered, two heights in 3-D)."""
    ang = (np.arange(k) + rng.uniform(-0.3, 0.3, k)) * 2 * np.pi / k
    r = rng.uniform(4.0, 6.0, k)
    a = np.zeros((k, 3))
    a[:, 0], a[:, 1] = 5 + r * np.cos(ang), 5 + r * np.sin(ang)
    if dims == 3:
        a[:, 2] = np.where(np.arange(k) % 2 == 0, 0.3, 3.0) + rng.uniform(-0.2, 0.2, k)
    return a


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), dims=st.sampled_from([2, 3]), extra=st.integers(1, 4))
def test_chan_is_never_far_worse_than_gauss_newton(seed: int, dims: int, extra: int) -> None:
    rng = np.random.default_rng(seed)
    k = dims + extra  # dims + 1 (the exact case) to dims + 4
    anchors = _geometry(rng, dims, k)
    n = 100
    p = np.zeros((n, 3))
    p[:, :2] = 5 + rng.uniform(-2.5, 2.5, (n, 2))
    if dims == 3:
        p[:, 2] = rng.uniform(0.8, 2.5, n)
    toa = np.linalg.norm(p[:, None, :] - anchors[None], axis=2) + rng.normal(0, SIGMA_M, (n, k))
    chan = solve_tdoa_chan(anchors, toa, dims=dims, sigma_m=SIGMA_M, bounds=ROOM)
    pa, pb = np.zeros((n, k - 1), int), np.tile(np.arange(1, k), (n, 1))
    cov = np.broadcast_to(SIGMA_M**2 * (np.eye(k - 1) + 1), (n, k - 1, k - 1)).copy()
    gn = solve_tdoa(anchors, pa, pb, toa[:, 1:] - toa[:, :1], dims=dims, cov_meas=cov, x0=p)
    e_chan = np.linalg.norm(chan.xyz_m[:, :dims] - p[:, :dims], axis=1)
    e_gn = np.linalg.norm(gn.xyz_m[:, :dims] - p[:, :dims], axis=1)
    solved = np.isfinite(e_gn)
    assert np.all(np.isfinite(e_chan[solved]))
    assert np.all(e_chan[solved] <= 3 * e_gn[solved] + 0.01)

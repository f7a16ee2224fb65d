"""Synthetic TDoA geometries with known truth for the solver tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The paper's room: anchors A, B, C (2-D; z ignored).
PAPER_ROOM = np.array([[5.2, 4.3, 0.0], [0.0, 0.0, 0.0], [0.0, 4.3, 0.0]])
#: A 4-anchor rectangle in 2-D (the paper room plus the fourth corner).
RECT_ROOM = np.array([[5.2, 4.3, 0.0], [0.0, 0.0, 0.0], [0.0, 4.3, 0.0], [5.2, 0.0, 0.0]])
#: An 8-anchor 3-D room, 8 m x 6 m, anchors near the floor and the ceiling.
ROOM_3D = np.array(
    [
        [0.0, 0.0, 0.2], [8.0, 0.0, 0.2], [8.0, 6.0, 0.2], [0.0, 6.0, 0.2],
        [0.0, 0.0, 2.8], [8.0, 0.0, 3.0], [8.0, 6.0, 2.8], [0.0, 6.0, 3.1],
    ]
)  # fmt: skip


@dataclass(frozen=True)
class Batch:
    """n epochs of TDoA against anchor 0 with their truth.

    truth (n, 3); toa (n, K) arrival ranges with a random common offset; pair_a, pair_b,
    ddiff (n, K-1); cov (n, K-1, K-1) = sigma^2 (I + 1 1^T).
    """

    anchors: np.ndarray
    dims: int
    sigma_m: float
    truth: np.ndarray
    toa: np.ndarray
    pair_a: np.ndarray
    pair_b: np.ndarray
    ddiff: np.ndarray
    cov: np.ndarray


def make_batch(
    anchors: np.ndarray, dims: int, truth: np.ndarray, sigma_m: float, seed: int
) -> Batch:
    """Return arrivals with iid N(0, sigma_m^2) noise per anchor and the pairs against anchor 0."""
    rng = np.random.default_rng(seed)
    n, k = truth.shape[0], anchors.shape[0]
    dist = np.linalg.norm(truth[:, None, :dims] - anchors[None, :, :dims], axis=2)
    toa = dist + rng.normal(0.0, sigma_m, dist.shape) + rng.uniform(-50, 50, (n, 1))
    pair_a = np.zeros((n, k - 1), dtype=np.int64)
    pair_b = np.tile(np.arange(1, k), (n, 1))
    cov = np.broadcast_to(sigma_m**2 * (np.eye(k - 1) + 1.0), (n, k - 1, k - 1)).copy()
    return Batch(anchors, dims, sigma_m, truth, toa, pair_a, pair_b,
                 toa[:, 1:] - toa[:, :1], cov)


def points_in(anchors: np.ndarray, dims: int, n: int, seed: int, inset: float = 0.15) -> np.ndarray:
    """Return n uniform points (n, 3) inside the anchors' bounding box shrunk by ``inset``."""
    rng = np.random.default_rng(seed)
    low, high = anchors.min(axis=0), anchors.max(axis=0)
    span = high - low
    pts = low + span * (inset + (1 - 2 * inset) * rng.uniform(size=(n, 3)))
    if dims == 2:
        pts[:, 2] = 0.0
    return pts


def error_m(xyz: np.ndarray, truth: np.ndarray, dims: int) -> np.ndarray:
    """Return the error vectors (n, dims)."""
    return (xyz - truth)[:, :dims]


def mse_tolerance(cov: np.ndarray, k_sigma: float = 4.0) -> float:
    """Return the relative tolerance of sum |e|^2 against sum trace(C).

    For Gaussian e_i ~ N(0, C_i), |e_i|^2 has mean tr C_i and variance 2 tr(C_i^2), so the
    relative standard deviation of sum |e_i|^2 / sum tr C_i is sqrt(2 sum tr(C_i^2)) / sum tr C_i.
    """
    tr = np.trace(cov, axis1=1, axis2=2)
    tr2 = np.einsum("nij,nji->n", cov, cov)
    return float(k_sigma * np.sqrt(2 * tr2.sum()) / tr.sum())

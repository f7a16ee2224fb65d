"""Benchmark the TDoA solvers: microseconds per fix for TRF, batched Gauss-Newton and Chan & Ho.

Run: .venv/bin/python benchmarks/bench_solvers.py [--n 100000] [--n-trf 400] [--repeat 3]

Synthetic epochs with 4.5 cm of arrival noise (150 ps, RADIO.md) in two geometries: the paper's
2-D room (3 anchors, 2 differences) and an 8-anchor 3-D room (7 differences against one
reference, full covariance sigma^2 (I + 1 1^T)). Figures are process CPU time per fix, the
best of --repeat runs (wall time on a shared 2-core machine measures the neighbours too; the
wall figure is printed beside it); the speed-up compares TRF and Gauss-Newton CPU times.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from workbench.solvers.chan import solve_tdoa_chan
from workbench.solvers.tdoa import solve_tdoa

PAPER_ROOM = np.array([[5.2, 4.3, 0.0], [0.0, 0.0, 0.0], [0.0, 4.3, 0.0]])
ROOM_3D = np.array(
    [
        [0.0, 0.0, 0.2], [8.0, 0.0, 0.2], [8.0, 6.0, 0.2], [0.0, 6.0, 0.2],
        [0.0, 0.0, 2.8], [8.0, 0.0, 3.0], [8.0, 6.0, 2.8], [0.0, 6.0, 3.1],
    ]
)  # fmt: skip
SIGMA_M = 0.045


def _epochs(anchors: np.ndarray, dims: int, n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    low, high = anchors.min(axis=0), anchors.max(axis=0)
    truth = low + (high - low) * (0.15 + 0.7 * rng.uniform(size=(n, 3)))
    if dims == 2:
        truth[:, 2] = 0.0
    dist = np.linalg.norm(truth[:, None, :dims] - anchors[None, :, :dims], axis=2)
    toa = dist + rng.normal(0.0, SIGMA_M, dist.shape)
    k = anchors.shape[0]
    return {
        "toa": toa,
        "pair_a": np.zeros((n, k - 1), dtype=np.int64),
        "pair_b": np.tile(np.arange(1, k), (n, 1)),
        "ddiff": toa[:, 1:] - toa[:, :1],
        "cov": np.broadcast_to(SIGMA_M**2 * (np.eye(k - 1) + 1.0), (n, k - 1, k - 1)).copy(),
    }


def _best_us_per_fix(run: Callable[[], object], n: int, repeat: int) -> tuple[float, float]:
    """Return the best (CPU, wall) microseconds per fix over ``repeat`` runs."""
    cpu, wall = np.inf, np.inf
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        run()
        cpu = min(cpu, time.process_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return cpu / n * 1e6, wall / n * 1e6


def _bench_geometry(name: str, anchors: np.ndarray, dims: int, args: argparse.Namespace) -> None:
    ep = _epochs(anchors, dims, args.n, seed=1)
    sub = {k: v[: args.n_trf] for k, v in ep.items()}

    def tdoa(e: dict[str, np.ndarray], method: str, **kw: object) -> Callable[[], object]:
        return lambda: solve_tdoa(anchors, e["pair_a"], e["pair_b"], e["ddiff"], dims=dims,
                                  cov_meas=e["cov"], method=method, **kw)

    rows = [
        ("trf", args.n_trf, _best_us_per_fix(tdoa(sub, "trf"), args.n_trf, args.repeat)),
        ("gn", args.n, _best_us_per_fix(tdoa(ep, "gn"), args.n, args.repeat)),
        ("trf soft_l1", args.n_trf,
         _best_us_per_fix(tdoa(sub, "trf", loss="soft_l1"), args.n_trf, args.repeat)),
        ("gn soft_l1", args.n,
         _best_us_per_fix(tdoa(ep, "gn", loss="soft_l1"), args.n, args.repeat)),
    ]
    for variant in ("two-step", "constrained"):
        if variant == "constrained" and anchors.shape[0] < dims + 2:
            continue
        def run(v: str = variant) -> object:
            return solve_tdoa_chan(anchors, ep["toa"], dims=dims, sigma_m=SIGMA_M, variant=v)
        label = "chan" if anchors.shape[0] == dims + 1 else f"chan {variant}"
        rows.append((label, args.n, _best_us_per_fix(run, args.n, args.repeat)))
        if anchors.shape[0] == dims + 1:
            break
    print(f"\n{name}: {anchors.shape[0]} anchors, {dims}-D, {anchors.shape[0] - 1} differences")
    print(f"  {'solver':<22}{'fixes':>9}{'cpu us/fix':>12}{'wall us/fix':>13}")
    for label, n, (cpu, wall) in rows:
        print(f"  {label:<22}{n:>9}{cpu:>12.2f}{wall:>13.2f}")
    us = {label: v[0] for label, _, v in rows}
    print(f"  TRF / GN per fix: {us['trf'] / us['gn']:.0f}x (linear), "
          f"{us['trf soft_l1'] / us['gn soft_l1']:.0f}x (soft_l1)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="fixes for GN and Chan")
    parser.add_argument("--n-trf", type=int, default=400, help="fixes for TRF (one call each)")
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure; the best counts")
    args = parser.parse_args()
    _bench_geometry("paper room", PAPER_ROOM, 2, args)
    _bench_geometry("3-D room", ROOM_3D, 3, args)


if __name__ == "__main__":
    main()

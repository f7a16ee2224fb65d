"""Node clocks: a 40-bit DW1000 counter driven by a noisy oscillator, per power-up.

World time ``t`` is float64 seconds. During one *life* (power-up to power-down)
a node's counter reads

    ticks(t) = start + ((t - t_boot) (1 + y0) + X(t) - X(t_boot)) / TICK_S   (mod 2^40)

with a random ``start``, a constant crystal offset ``y0`` and the time deviation
``X`` of the oscillator noise plus temperature drift, integrated on a uniform
grid (default 1 ms) and interpolated linearly. Noise processes (S_y(f) = h_a f^a):

* white FM (h0): phase random walk, variance h0/2 dt per step;
* random-walk FM (h-2): frequency random walk, variance 2 pi^2 h-2 dt per step;
* flicker FM (h-1): one Ornstein-Uhlenbeck frequency process per decade of
  correlation time from 10 grid steps to the session length, each of variance
  h-1 ln 10; their sum has S_y(f) close to h-1 / f over those decades.

Linear interpolation leaves out the white-FM wander inside one grid step
(sigma sqrt(h0/8 dt), 5 ps for the TCXO at 1 ms), far below timestamp noise.
Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from workbench.model.constants import TICK_S

#: The slow part of the fractional frequency (random walk + flicker) is kept every this many
#: grid steps; it only feeds the carrier-offset estimate (noise 0.03 ppm).
_RATE_DECIMATION = 10


def time_deviation_s(
    h0: float,
    h_1: float,
    h_2: float,
    n: int,
    grid_s: float,
    rng: np.random.Generator,
    flicker: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (x, y): time deviation x (n,), seconds, and slow fractional frequency y (n,).

    x[0] = 0; y is the random-walk plus flicker frequency (white FM has no finite
    instantaneous frequency, so it is only in x).
    """
    x = np.zeros(n)
    y = np.zeros(n)
    if h0 > 0:
        x[1:] = np.cumsum(rng.standard_normal(n - 1) * math.sqrt(h0 / 2.0 * grid_s))
    if h_2 > 0:
        steps = rng.standard_normal(n - 1) * math.sqrt(2.0 * math.pi**2 * h_2 * grid_s)
        y[1:] += np.cumsum(steps)
    if flicker and h_1 > 0:
        y += _flicker_frequency(h_1, n, grid_s, rng)
    if h_2 > 0 or (flicker and h_1 > 0):
        x[1:] += np.cumsum(y[:-1] * grid_s)
    return x, y


def _flicker_frequency(h_1: float, n: int, grid_s: float, rng: np.random.Generator) -> np.ndarray:
    """Return a sum of per-decade OU processes approximating flicker FM, shape (n,)."""
    span_s = n * grid_s
    k_lo = math.ceil(math.log10(10.0 * grid_s))
    k_hi = max(k_lo, math.ceil(math.log10(span_s)))
    var = h_1 * math.log(10.0)
    out = np.zeros(n)
    for k in range(k_lo, k_hi + 1):
        a = math.exp(-grid_s / 10.0**k)
        e = rng.standard_normal(n) * math.sqrt(var * (1.0 - a * a))
        e[0] = rng.standard_normal() * math.sqrt(var)  # start in the stationary state
        out += lfilter([1.0], [1.0, -a], e)
    return out


@dataclass(frozen=True, slots=True)
class Life:
    """One power-up of a node: world times [t_boot_s, t_end_s), counter start, crystal offset."""

    t_boot_s: float
    t_end_s: float
    start_ticks: int
    offset_ppm: float


class NodeClock:
    """A node's counter over the whole session, across reboots; vectorized over times."""

    def __init__(
        self, grid_s: float, x_s: np.ndarray, y_slow: np.ndarray, lives: tuple[Life, ...]
    ) -> None:
        self.grid_s = grid_s
        self._x = x_s
        self._y = y_slow[::_RATE_DECIMATION].copy()
        self.lives = lives
        self._boots = np.array([lf.t_boot_s for lf in lives])
        self._ends = np.array([lf.t_end_s for lf in lives])
        self._y0 = np.array([lf.offset_ppm * 1e-6 for lf in lives])
        self._starts = np.array([lf.start_ticks for lf in lives], dtype=np.int64)
        self._x_boot = self.deviation_s(self._boots)

    def deviation_s(self, t_s: np.ndarray) -> np.ndarray:
        """Return the noise-and-temperature time deviation X(t), seconds, same shape as t_s."""
        return _interp_uniform(self._x, self.grid_s, np.asarray(t_s, dtype=float))

    def life_of(self, t_s: np.ndarray) -> np.ndarray:
        """Return the index of the life running at each time, or -1 where the node is down."""
        t = np.asarray(t_s, dtype=float)
        idx = np.searchsorted(self._boots, t, side="right") - 1
        safe = np.clip(idx, 0, len(self.lives) - 1)
        up = (idx >= 0) & (t < self._ends[safe])
        return np.where(up, idx, -1)

    def local_s(self, t_s: np.ndarray, life: np.ndarray) -> np.ndarray:
        """Return the node's own elapsed time since boot, seconds, at world times ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        tb = self._boots[life]
        return (t - tb) * (1.0 + self._y0[life]) + self.deviation_s(t) - self._x_boot[life]

    def ticks(
        self, t_s: np.ndarray, life: np.ndarray, extra_ticks: np.ndarray | float = 0.0
    ) -> np.ndarray:
        """Return unwrapped integer counter readings (int64) at ``t_s``, rounded to the tick.

        ``extra_ticks`` (same shape or scalar) is added before rounding: noise,
        antenna-delay error and biases expressed in ticks.
        """
        k = np.rint(self.local_s(t_s, life) / TICK_S + extra_ticks).astype(np.int64)
        return self._starts[life] + k

    def time_of(self, ticks: np.ndarray, life: np.ndarray) -> np.ndarray:
        """Return the world times (s) at which the counter reads ``ticks`` (unwrapped int64)."""
        local = (np.asarray(ticks, dtype=np.int64) - self._starts[life]).astype(float) * TICK_S
        tb, rate, xb = self._boots[life], 1.0 + self._y0[life], self._x_boot[life]
        t = tb + local / rate
        for _ in range(4):  # contraction factor |dX/dt| << 1: converges to float precision
            t = tb + (local - (self.deviation_s(t) - xb)) / rate
        return t

    def periodic(
        self, period_s: float, phase_s: float, until_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (life, unwrapped ticks) of a schedule periodic in the node's own time.

        In every life the k-th instant is ``phase_s + k period_s`` of local time
        after boot, for as long as the life lasts and the world time is below
        ``until_s``; shapes (n,), in time order.
        """
        lives, ticks = [], []
        for i, lf in enumerate(self.lives):
            end_s = min(lf.t_end_s, until_s)
            if end_s <= lf.t_boot_s:
                continue
            span = float(self.local_s(np.array([end_s]), np.array([i]))[0])
            k = np.arange(max(0, int(np.ceil((span - phase_s) / period_s))))
            ticks.append(
                lf.start_ticks + np.rint((phase_s + k * period_s) / TICK_S).astype(np.int64)
            )
            lives.append(np.full(len(k), i, dtype=np.int64))
        if not lives:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(lives), np.concatenate(ticks)

    def rate(self, t_s: np.ndarray, life: np.ndarray) -> np.ndarray:
        """Return the counter's rate relative to true time, 1 + y0 + y_slow(t), at ``t_s``."""
        slow = _interp_uniform(
            self._y, self.grid_s * _RATE_DECIMATION, np.asarray(t_s, dtype=float)
        )
        return 1.0 + self._y0[life] + slow


def _interp_uniform(values: np.ndarray, step: float, t: np.ndarray) -> np.ndarray:
    """Return ``values`` (sampled every ``step`` from 0) linearly interpolated at ``t``."""
    pos = np.clip(t / step, 0.0, len(values) - 1.000001)
    i = pos.astype(np.int64)
    frac = pos - i
    return values[i] * (1.0 - frac) + values[i + 1] * frac

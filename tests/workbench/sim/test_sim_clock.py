"""Oscillator model: Allan deviation of the presets, counter inversion, local schedules."""

from __future__ import annotations

import math

import numpy as np

from workbench.model.constants import TICK_S
from workbench.sim.clock import Life, NodeClock, time_deviation_s
from workbench.sim.radio_config import CLOCK_PRESETS

GRID_S = 1e-3


def _adev2(x: np.ndarray, m: int, grid_s: float) -> float:
    """Return the overlapping Allan variance at tau = m grid_s from phase samples x (s)."""
    d2 = x[2 * m :] - 2 * x[m:-m] + x[: -2 * m]
    return float(np.mean(d2**2) / (2 * (m * grid_s) ** 2))


def _theory_adev(h0: float, h_1: float, h_2: float, tau_s: float) -> float:
    """Return sqrt(h0 / (2 tau) + 2 ln2 h-1 + (2 pi^2 / 3) h-2 tau)."""
    return math.sqrt(h0 / (2 * tau_s) + 2 * math.log(2) * h_1 + 2 * math.pi**2 / 3 * h_2 * tau_s)


def test_tcxo_preset_theory_matches_radio_md_figures() -> None:
    h = CLOCK_PRESETS["tcxo"]
    # RADIO.md quotes 1.0e-9 at 0.1 s and 4.9e-10 at 1 s (two significant figures).
    assert abs(_theory_adev(*h, 0.1) - 1.0e-9) <= 0.05e-9
    assert abs(_theory_adev(*h, 1.0) - 4.9e-10) <= 0.05e-10


def test_simulated_tcxo_allan_deviation_matches_preset() -> None:
    h = CLOCK_PRESETS["tcxo"]
    n_clocks, n = 16, 300_000  # 16 independent clocks of 300 s on the 1 ms grid
    rng = np.random.default_rng(42)
    per_clock = {0.1: [], 1.0: []}
    for _ in range(n_clocks):
        x, _ = time_deviation_s(*h, n, GRID_S, rng)
        for tau in per_clock:
            per_clock[tau].append(_adev2(x, round(tau / GRID_S), GRID_S))
    for tau, values in per_clock.items():
        v = np.array(values)
        est = math.sqrt(v.mean())
        # Statistical tolerance from the data: 4 standard errors of the mean Allan
        # variance across the independent clocks (halved for the deviation), plus
        # 1 % for the flicker term, which the per-decade OU sum only approximates
        # (flicker is 1-4 % of the variance at these tau).
        rel_tol = 4 * v.std(ddof=1) / math.sqrt(n_clocks) / v.mean() / 2 + 0.01
        assert abs(est / _theory_adev(*h, tau) - 1) < rel_tol, (tau, est, rel_tol)


def test_crystal_preset_is_several_times_noisier_than_tcxo() -> None:
    ratio = _theory_adev(*CLOCK_PRESETS["crystal"], 1.0) / _theory_adev(*CLOCK_PRESETS["tcxo"], 1.0)
    assert 3.0 <= ratio <= 10.0  # RADIO.md: a plain crystal is 3-10x worse


def _clock(offset_ppm: float = 12.5) -> NodeClock:
    rng = np.random.default_rng(3)
    x, y = time_deviation_s(*CLOCK_PRESETS["crystal"], 30_000, GRID_S, rng)
    lives = (Life(0.0, 10.0, 2**40 - 10**9, offset_ppm), Life(12.0, 29.0, 5, -3.0))
    return NodeClock(GRID_S, x, y, lives)


def test_time_of_inverts_ticks_to_below_a_picosecond() -> None:
    clock = _clock()
    t = np.linspace(0.001, 9.99, 1000)
    life = clock.life_of(t)
    ticks = clock.ticks(t, life)
    back = clock.time_of(ticks, life)
    assert np.abs(back - t).max() < 0.5 * TICK_S + 1e-12  # rounding to the tick, nothing more


def test_life_of_marks_the_reboot_gap_as_down() -> None:
    clock = _clock()
    life = clock.life_of(np.array([0.0, 9.999, 10.0, 11.9, 12.0, 28.9, 29.0]))
    assert life.tolist() == [0, 0, -1, -1, 1, 1, -1]


def test_rate_reflects_crystal_offset() -> None:
    clock = _clock(offset_ppm=12.5)
    t = np.linspace(1.0, 9.0, 50)
    local = clock.local_s(t, np.zeros(50, dtype=np.int64))
    slope = np.polyfit(t, local, 1)[0]
    assert abs((slope - 1) * 1e6 - 12.5) < 0.05  # crystal preset wanders by < 0.01 ppm in 10 s


def test_periodic_schedule_is_periodic_in_local_time_and_restarts_per_life() -> None:
    clock = _clock()
    life, ticks = clock.periodic(0.5, 0.25, until_s=29.0)
    first = ticks[life == 0]
    assert np.all(np.diff(first) == round(0.5 / TICK_S))
    assert len(first) == 20 and np.count_nonzero(life == 1) == 34
    assert ticks[life == 1][0] == 5 + round(0.25 / TICK_S)

"""Build the world's radios from a scenario: clocks (with reboots), antenna errors, temperature.

Random streams are keyed by (seed, purpose, unit index), so one unit's draws do
not depend on how many other units the scenario has.
"""

from __future__ import annotations

import math

import numpy as np

from workbench.model.constants import TS_WRAP
from workbench.model.events import Role
from workbench.sim.channel import Unit, temperature_c
from workbench.sim.clock import Life, NodeClock, time_deviation_s
from workbench.sim.scenario import Scenario
from workbench.sim.trajectory import StaticTrajectory, Trajectory

#: Random-stream purposes (the second element of every stream key).
RNG_UNIT, RNG_STAGE, RNG_HOST, RNG_LINK = 1, 2, 3, 4
#: Clocks run this far past the session end so that late replies stay on the grid.
_MARGIN_S = 2.0


def stream(seed: int, purpose: int, index: int) -> np.random.Generator:
    """Return the random generator of one purpose and index under ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(purpose, index)))


def unit_ids(scenario: Scenario) -> list[str]:
    """Return every unit id in unit-index order: infrastructure (survey order), then tags."""
    return scenario.infrastructure + [t.id for t in scenario.tags]


def _lives(
    scenario: Scenario, node: str, rng: np.random.Generator, first_ppm: float
) -> tuple[Life, ...]:
    """Return the power-ups of ``node``: one at t = 0 and one after every scheduled reboot."""
    spread = scenario.radio.clock.offset_spread_ppm
    boots = [0.0] + [r.at_s + r.down_s for r in scenario.reboots if r.node == node]
    ends = [r.at_s for r in scenario.reboots if r.node == node] + [
        scenario.duration_s + _MARGIN_S / 2
    ]
    lives = []
    for i, (tb, te) in enumerate(zip(boots, ends)):
        start = int(rng.integers(0, TS_WRAP))
        ppm = first_ppm if i == 0 else float(rng.uniform(-spread, spread))
        lives.append(Life(tb, te, start, ppm))
    return tuple(lives)


def _temperature(scenario: Scenario, rng: np.random.Generator) -> tuple[float, float]:
    tc = scenario.radio.temperature
    return tc.start_c + float(rng.uniform(-tc.spread_c, tc.spread_c)), float(
        rng.uniform(0, 2 * math.pi)
    )


def _build_unit(scenario: Scenario, index: int, node: str, trajectory: Trajectory) -> Unit:
    r, ck = scenario.radio, scenario.radio.clock
    rng = stream(scenario.seed, RNG_UNIT, index)
    first_ppm = float(rng.uniform(-ck.offset_spread_ppm, ck.offset_spread_ppm))
    first_ppm = ck.offsets_ppm.get(node, first_ppm)
    lives = _lives(scenario, node, rng, first_ppm)
    tx_err, rx_err = rng.uniform(-r.ant_delay_spread_ticks, r.ant_delay_spread_ticks, 2)
    temp_start, phase = _temperature(scenario, rng)
    grid_s = ck.grid_ms * 1e-3
    n = math.ceil((scenario.duration_s + _MARGIN_S) / grid_s) + 2
    x, y = time_deviation_s(*ck.noise_of(node), n, grid_s, rng, ck.flicker)
    unit = Unit(
        index,
        node,
        NodeClock(grid_s, x, y, lives),
        trajectory,
        float(tx_err),
        float(rx_err),
        temp_start,
        phase,
    )
    if ck.temp_coeff_ppm_per_c != 0.0 and _temperature_varies(scenario):
        unit = _with_temperature_drift(unit, scenario, x, y, grid_s)
    return unit


def _temperature_varies(scenario: Scenario) -> bool:
    tc = scenario.radio.temperature
    return tc.ramp_c_per_min != 0.0 or tc.sine_amplitude_c != 0.0


def _with_temperature_drift(
    unit: Unit, scenario: Scenario, x: np.ndarray, y: np.ndarray, grid_s: float
) -> Unit:
    """Return ``unit`` whose clock also drifts by temp_coeff x (T(t) - T(0)) in frequency."""
    t = np.arange(len(x)) * grid_s
    temp = temperature_c(scenario.radio.temperature, unit.temp_start_c, unit.temp_phase_rad, t)
    y_temp = scenario.radio.clock.temp_coeff_ppm_per_c * 1e-6 * (temp - temp[0])
    x2 = x.copy()
    x2[1:] += np.cumsum(y_temp[:-1] * grid_s)
    clock = NodeClock(grid_s, x2, y + y_temp, unit.clock.lives)
    return Unit(
        unit.index,
        unit.id,
        clock,
        unit.trajectory,
        unit.tx_err_ticks,
        unit.rx_err_ticks,
        unit.temp_start_c,
        unit.temp_phase_rad,
    )


def build_units(scenario: Scenario) -> list[Unit]:
    """Return every radio of the scenario, in :func:`unit_ids` order."""
    units = []
    for i, node in enumerate(scenario.infrastructure):
        pos = scenario.survey.node(node).position_m
        units.append(_build_unit(scenario, i, node, StaticTrajectory(pos)))
    base = len(units)
    for j, spec in enumerate(scenario.tags):
        units.append(_build_unit(scenario, base + j, spec.id, spec.trajectory))
    return units


def role_of(scenario: Scenario, node: str) -> Role:
    """Return the role of an infrastructure node from the survey."""
    return scenario.survey.node(node).role

"""The ``[radio]`` table of a scenario: clocks, timestamp noise, biases, NLOS regions, loss.

Defaults follow /shared/RADIO.md; rows marked *assumption* there are parameters
here with the default stated in docs/simulator.md. ``ideal = true`` changes the
default of every random error source to zero (explicit keys still win), so a
test can check exact geometry or switch one source back on by itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from workbench.model.constants import NOMINAL_ANT_DELAY_TICKS
from workbench.sim.tables import Table

#: Oscillator noise presets (h0, h-1, h-2), fractional-frequency PSD coefficients.
#: ``tcxo`` is RADIO.md's; ``crystal`` has 25x the variance (5x the Allan
#: deviation, inside RADIO.md's 3-10x, an assumption); ``ideal`` is noiseless.
CLOCK_PRESETS: dict[str, tuple[float, float, float]] = {
    "tcxo": (2e-19, 7e-21, 2e-20),
    "crystal": (5e-18, 1.75e-19, 5e-19),
    "ideal": (0.0, 0.0, 0.0),
}


@dataclass(frozen=True, slots=True)
class ClockConfig:
    """Per-node oscillators: crystal offset spread, explicit offsets, noise, temperature slope."""

    h0: float
    h_1: float
    h_2: float
    flicker: bool = True
    grid_ms: float = 1.0
    offset_spread_ppm: float = 10.0
    offsets_ppm: dict[str, float] = field(default_factory=dict)
    temp_coeff_ppm_per_c: float = 0.2
    #: Per-node oscillator noise (h0, h-1, h-2) that replaces the table's own for that node.
    noise: dict[str, tuple[float, float, float]] = field(default_factory=dict)

    def noise_of(self, node: str) -> tuple[float, float, float]:
        """Return (h0, h-1, h-2) of ``node``: its own ``[radio.clock.nodes.ID]`` or the table's."""
        return self.noise.get(node, (self.h0, self.h_1, self.h_2))


@dataclass(frozen=True, slots=True)
class TemperatureConfig:
    """Node temperature: ``start_c`` (+- ``spread_c`` per node) + ramp + sine, degC."""

    start_c: float = 25.0
    spread_c: float = 0.0
    ramp_c_per_min: float = 0.0
    sine_amplitude_c: float = 0.0
    sine_period_s: float = 600.0


@dataclass(frozen=True, slots=True)
class NlosRegion:
    """An obstacle: an axis-aligned box, or a polygon in x-y extruded over ``z_range_m``.

    A path that crosses it gets a lognormal positive range bias (mean
    ``bias_mean_m``, log-sigma ``bias_log_sigma``), ``extra_loss_db`` more path
    loss and an rxp - fpp gap of about ``gap_db`` (never below ``min_gap_db``).
    """

    name: str
    lo_m: tuple[float, float, float]
    hi_m: tuple[float, float, float]
    polygon_m: tuple[tuple[float, float], ...] = ()
    bias_mean_m: float = 0.3
    bias_log_sigma: float = 0.5
    extra_loss_db: float = 8.0
    gap_db: float = 14.0
    gap_sigma_db: float = 1.5
    min_gap_db: float = 10.5
    loss_prob: float = 0.2
    outlier_prob: float = 0.02


@dataclass(frozen=True, slots=True)
class RadioConfig:
    """The radio model (docs/simulator.md, ``[radio]``)."""

    ideal: bool
    clock: ClockConfig
    temperature: TemperatureConfig
    nlos: tuple[NlosRegion, ...]
    timestamp_noise_ps: float = 150.0
    ant_delay_ticks: int = NOMINAL_ANT_DELAY_TICKS
    ant_delay_spread_ticks: float = 30.0
    ant_delay_mm_per_c: float = 2.15
    range_bias: bool = True
    ref_power_dbm: float = -77.0
    ref_distance_m: float = 5.0
    path_loss_exponent: float = 2.0
    shadowing_db: float = 1.0
    los_gap_db: float = 1.5
    los_gap_sigma_db: float = 0.5
    sensitivity_dbm: float = -100.0
    cfo_noise_ppm: float = 0.03
    loss_prob: float = 0.02
    frame_air_us: float = 180.0
    outlier_range_m: tuple[float, float] = (1.0, 5.0)


def _parse_clock(tab: Table, ideal: bool, nodes: list[str]) -> ClockConfig:
    preset = tab.string("preset", "ideal" if ideal else "tcxo", tuple(CLOCK_PRESETS))
    h0, h1, h2 = CLOCK_PRESETS[preset]
    offsets = tab.table("offsets_ppm")
    explicit = {}
    for node in offsets.raw:
        if node not in nodes:
            raise offsets.error(node, f"{node!r} is not a node of the scenario")
        explicit[node] = offsets.number(node, min_value=-100.0, max_value=100.0)
    h0, h1, h2 = (
        tab.number("h0", h0, min_value=0.0),
        tab.number("h_1", h1, min_value=0.0),
        tab.number("h_2", h2, min_value=0.0),
    )
    cfg = ClockConfig(
        h0=h0,
        h_1=h1,
        h_2=h2,
        flicker=tab.boolean("flicker", True),
        grid_ms=tab.number("grid_ms", 1.0, min_value=0.01, max_value=100.0),
        offset_spread_ppm=tab.number("offset_spread_ppm", 10.0, min_value=0.0, max_value=100.0),
        offsets_ppm=explicit,
        temp_coeff_ppm_per_c=tab.number("temp_coeff_ppm_per_c", 0.2),
        noise=_parse_node_noise(tab.table("nodes"), nodes, (h0, h1, h2)),
    )
    tab.finish()
    return cfg


def _parse_node_noise(
    tab: Table, nodes: list[str], default: tuple[float, float, float]
) -> dict[str, tuple[float, float, float]]:
    """Return node -> (h0, h-1, h-2) of ``[radio.clock.nodes.ID]`` tables (preset, then keys)."""
    out = {}
    for node in tab.raw:
        if node not in nodes:
            raise tab.error(node, f"{node!r} is not a node of the scenario")
        sub = tab.table(node)
        base = default
        if sub.has("preset"):
            base = CLOCK_PRESETS[sub.string("preset", choices=tuple(CLOCK_PRESETS))]
        out[node] = (
            sub.number("h0", base[0], min_value=0.0),
            sub.number("h_1", base[1], min_value=0.0),
            sub.number("h_2", base[2], min_value=0.0),
        )
        sub.finish()
    return out


def _parse_temperature(tab: Table) -> TemperatureConfig:
    cfg = TemperatureConfig(
        start_c=tab.number("start_c", 25.0, min_value=-40.0, max_value=85.0),
        spread_c=tab.number("spread_c", 0.0, min_value=0.0),
        ramp_c_per_min=tab.number("ramp_c_per_min", 0.0),
        sine_amplitude_c=tab.number("sine_amplitude_c", 0.0, min_value=0.0),
        sine_period_s=tab.number("sine_period_s", 600.0, positive=True),
    )
    tab.finish()
    return cfg


def _parse_region(tab: Table, index: int, ideal: bool) -> NlosRegion:
    name = tab.string("name", f"region{index}")
    if tab.has("polygon_m"):
        poly = tab.raw_value("polygon_m")
        if not isinstance(poly, list) or len(poly) < 3:
            raise tab.error("polygon_m", "must list at least 3 [x, y] corners")
        pts = tuple(
            Table({"p": p}, tab.key(f"polygon_m[{i}]"), tab.source).vector("p", sizes=(2,))
            for i, p in enumerate(poly)
        )
        z_lo, z_hi = tab.vector("z_range_m", [-1e3, 1e3], sizes=(2,))
        xs, ys = [p[0] for p in pts], [p[1] for p in pts]
        lo, hi = (min(xs), min(ys), z_lo), (max(xs), max(ys), z_hi)
    else:
        lo, hi = tab.point3("min_m"), tab.point3("max_m")
        pts = ()
    if any(a >= b for a, b in zip(lo, hi)):
        raise tab.error(
            "max_m" if not pts else "z_range_m", "must be above the minimum on every axis"
        )
    region = NlosRegion(
        name=name,
        lo_m=lo,
        hi_m=hi,
        polygon_m=pts,  # type: ignore[arg-type]
        bias_mean_m=tab.number("bias_mean_m", 0.3, min_value=0.0),
        bias_log_sigma=tab.number("bias_log_sigma", 0.0 if ideal else 0.5, min_value=0.0),
        extra_loss_db=tab.number("extra_loss_db", 8.0, min_value=0.0),
        gap_db=tab.number("gap_db", 14.0, min_value=0.0),
        gap_sigma_db=tab.number("gap_sigma_db", 0.0 if ideal else 1.5, min_value=0.0),
        min_gap_db=tab.number("min_gap_db", 10.5, min_value=0.0),
        loss_prob=tab.number("loss_prob", 0.0 if ideal else 0.2, min_value=0.0, max_value=1.0),
        outlier_prob=tab.number(
            "outlier_prob", 0.0 if ideal else 0.02, min_value=0.0, max_value=1.0
        ),
    )
    tab.finish()
    return region


def parse_radio(tab: Table, nodes: list[str]) -> RadioConfig:
    """Return the radio model of a ``[radio]`` table; ``nodes`` are the ids offsets may name."""
    ideal = tab.boolean("ideal", False)
    z = 0.0 if ideal else None

    def noise(name: str, default: float, max_value: float | None = None) -> float:
        return tab.number(name, default if z is None else z, min_value=0.0, max_value=max_value)

    cfg = RadioConfig(
        ideal=ideal,
        clock=_parse_clock(tab.table("clock"), ideal, nodes),
        temperature=_parse_temperature(tab.table("temperature")),
        nlos=tuple(_parse_region(t, i, ideal) for i, t in enumerate(tab.tables("nlos"))),
        timestamp_noise_ps=noise("timestamp_noise_ps", 150.0),
        ant_delay_ticks=tab.integer("ant_delay_ticks", NOMINAL_ANT_DELAY_TICKS, min_value=0),
        ant_delay_spread_ticks=noise("ant_delay_spread_ticks", 30.0),
        ant_delay_mm_per_c=tab.number("ant_delay_mm_per_c", 2.15),
        range_bias=tab.boolean("range_bias", not ideal),
        ref_power_dbm=tab.number("ref_power_dbm", -77.0),
        ref_distance_m=tab.number("ref_distance_m", 5.0, positive=True),
        path_loss_exponent=tab.number("path_loss_exponent", 2.0, positive=True),
        shadowing_db=noise("shadowing_db", 1.0),
        los_gap_db=tab.number("los_gap_db", 1.5, min_value=0.0),
        los_gap_sigma_db=noise("los_gap_sigma_db", 0.5),
        sensitivity_dbm=tab.number("sensitivity_dbm", -100.0),
        cfo_noise_ppm=noise("cfo_noise_ppm", 0.03),
        loss_prob=noise("loss_prob", 0.02, max_value=1.0),
        frame_air_us=tab.number("frame_air_us", 180.0, min_value=0.0),
    )
    tab.finish()
    return cfg

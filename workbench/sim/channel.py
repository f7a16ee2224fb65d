"""The radio channel: delayed transmissions and receptions with every error the model has.

A transmission is planned in the transmitter's own ticks; the DW1000 ignores
the low 9 bits of a delayed-TX time, and the reported TX_STAMP (planned with
those bits cleared, plus the configured antenna delay) is exact: the frame
leaves the antenna when the transmitter's counter reads TX_STAMP, plus the
unit's antenna-delay error. A reception is stamped in the receiver's ticks at
the arrival time plus: the receiver's antenna-delay error, the power-dependent
range bias (APS011), the NLOS bias of every obstacle the path crosses, and
Gaussian timestamp noise; then rounded to the tick. Everything is vectorized
over (transmission, receiver) pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.model.constants import C_AIR_M_S, TICK_S
from workbench.sim.clock import NodeClock
from workbench.sim.nlos import crossings
from workbench.sim.radio_config import RadioConfig, TemperatureConfig
from workbench.sim.trajectory import Trajectory

#: Delayed TX ignores the low 9 bits of the programmed time (8.01 ns steps).
DELAYED_TX_MASK = ~np.int64(0x1FF)
#: APS011 range bias versus received power at 64 MHz PRF: (dBm, metres), linear between, clipped.
RANGE_BIAS_DBM = np.array([-93.0, -77.0, -61.0])
RANGE_BIAS_M = np.array([0.081, 0.0, -0.110])


@dataclass(frozen=True, slots=True)
class Unit:
    """One radio of the world: its clock, position, antenna-delay errors and temperature."""

    index: int
    id: str
    clock: NodeClock
    trajectory: Trajectory
    tx_err_ticks: float
    rx_err_ticks: float
    temp_start_c: float
    temp_phase_rad: float


@dataclass(frozen=True, slots=True)
class Reception:
    """Receptions of many (transmission, receiver) pairs; every array has shape (m,)."""

    t_arr_s: np.ndarray
    life: np.ndarray
    ts: np.ndarray
    rxp_dbm: np.ndarray
    fpp_dbm: np.ndarray
    cfo_ppm: np.ndarray
    ok: np.ndarray
    heard: np.ndarray


def temperature_c(
    cfg: TemperatureConfig, start_c: float, phase_rad: float, t_s: np.ndarray
) -> np.ndarray:
    """Return a unit's temperature (degC) at world times ``t_s``: start + ramp + sine."""
    t = np.asarray(t_s, dtype=float)
    wave = np.sin(2 * np.pi * t / cfg.sine_period_s + phase_rad) - np.sin(phase_rad)
    return start_c + cfg.ramp_c_per_min * t / 60.0 + cfg.sine_amplitude_c * wave


def range_bias_m(rxp_dbm: np.ndarray) -> np.ndarray:
    """Return the DW1000 leading-edge range bias (m) at received power ``rxp_dbm``."""
    return np.interp(rxp_dbm, RANGE_BIAS_DBM, RANGE_BIAS_M)


class Channel:
    """The world's radios and the air between them."""

    def __init__(self, units: list[Unit], radio: RadioConfig) -> None:
        self.units = units
        self.radio = radio
        self._temp = radio.temperature

    def temp_c(self, node: int, t_s: np.ndarray) -> np.ndarray:
        """Return the temperature (degC) of unit ``node`` at world times ``t_s``."""
        u = self.units[node]
        return temperature_c(self._temp, u.temp_start_c, u.temp_phase_rad, t_s)

    def _delay_drift_ticks(self, node: int, t_s: np.ndarray) -> np.ndarray:
        """Return the antenna-delay change (ticks, each way) since t = 0 from temperature."""
        if self.radio.ant_delay_mm_per_c == 0.0:
            return np.zeros(np.shape(t_s))
        d_c = self.temp_c(node, t_s) - self.units[node].temp_start_c
        return d_c * self.radio.ant_delay_mm_per_c * 1e-3 / C_AIR_M_S / TICK_S

    def positions_m(self, node: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """Return positions (m, 3), metres, of units ``node`` (m,) at times ``t_s`` (m,)."""
        out = np.empty((len(node), 3))
        for k in np.unique(node).tolist():
            sel = node == k
            out[sel] = self.units[k].trajectory.positions_m(t_s[sel])
        return out

    def transmit(
        self, node: int, planned: np.ndarray, life: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (TX_STAMP unwrapped ticks, on-air world time s) of delayed transmissions."""
        stamp = (planned & DELAYED_TX_MASK) + self.radio.ant_delay_ticks
        u = self.units[node]
        t = u.clock.time_of(stamp, life)
        err = u.tx_err_ticks + self._delay_drift_ticks(node, t)
        return stamp, t + err * TICK_S

    def receive(
        self,
        tx_node: np.ndarray,
        t_air_s: np.ndarray,
        rx_node: np.ndarray,
        rng: np.random.Generator,
    ) -> Reception:
        """Return what ``rx_node`` (m,) stamp for frames of ``tx_node`` (m,) sent at ``t_air_s``."""
        m, r = len(tx_node), self.radio
        draws = rng.standard_normal((5, m))
        uni = rng.random((3, m))
        p_tx = self.positions_m(tx_node, t_air_s)
        p_rx = self.positions_m(rx_node, t_air_s)
        dist = np.linalg.norm(p_rx - p_tx, axis=1)
        t_arr = t_air_s + dist / C_AIR_M_S
        path = _PathEffects.compute(r, p_tx, p_rx, draws[4], uni)
        rxp, gap = self._power_and_gap(dist, path, draws[0], draws[1])
        bias_m = path.bias_m + (range_bias_m(rxp) if r.range_bias else 0.0)
        extra = bias_m / C_AIR_M_S / TICK_S + draws[2] * (r.timestamp_noise_ps * 1e-12 / TICK_S)
        life, ts, rate_rx = self._stamp(rx_node, t_arr, extra)
        rate_tx = self._rates(tx_node, t_air_s)
        cfo = (rate_tx / rate_rx - 1.0) * 1e6 + r.cfo_noise_ppm * draws[3]
        heard = (life >= 0) & (rxp >= r.sensitivity_dbm)
        ok = heard & (uni[0] >= np.where(path.nlos, path.loss_prob, r.loss_prob))
        return Reception(t_arr, life, ts, rxp, rxp - gap, cfo, ok, heard)

    def _power_and_gap(
        self, dist_m: np.ndarray, path: _PathEffects, n_shadow: np.ndarray, n_gap: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return received power (dBm) and rxp - fpp gap (dB) per path."""
        r = self.radio
        rxp = (
            r.ref_power_dbm
            - 10.0 * r.path_loss_exponent * np.log10(np.maximum(dist_m, 0.1) / r.ref_distance_m)
            - path.extra_loss_db
            + r.shadowing_db * n_shadow
        )
        gap = np.where(
            path.nlos,
            np.maximum(path.gap_db + path.gap_sigma_db * n_gap, path.min_gap_db),
            np.abs(r.los_gap_db + r.los_gap_sigma_db * n_gap),
        )
        return rxp, gap

    def _stamp(
        self, rx_node: np.ndarray, t_arr_s: np.ndarray, extra_ticks: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (life, unwrapped RX stamp, clock rate) of each receiver at its arrival time."""
        m = len(rx_node)
        life = np.full(m, -1, dtype=np.int64)
        ts = np.zeros(m, dtype=np.int64)
        rate = np.ones(m)
        for k in np.unique(rx_node).tolist():
            sel = np.flatnonzero(rx_node == k)
            u, t = self.units[k], t_arr_s[sel]
            life[sel] = u.clock.life_of(t)
            lf = np.maximum(life[sel], 0)
            err = u.rx_err_ticks + self._delay_drift_ticks(k, t)
            ts[sel] = u.clock.ticks(t, lf, extra_ticks[sel] + err)
            rate[sel] = u.clock.rate(t, lf)
        return life, ts, rate

    def _rates(self, node: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        out = np.ones(len(node))
        for k in np.unique(node).tolist():
            sel = node == k
            clk = self.units[k].clock
            out[sel] = clk.rate(t_s[sel], np.maximum(clk.life_of(t_s[sel]), 0))
        return out


@dataclass(frozen=True, slots=True)
class _PathEffects:
    """What the obstacles on each path do: arrays (m,)."""

    nlos: np.ndarray
    bias_m: np.ndarray
    extra_loss_db: np.ndarray
    gap_db: np.ndarray
    gap_sigma_db: np.ndarray
    min_gap_db: np.ndarray
    loss_prob: np.ndarray

    @staticmethod
    def compute(
        r: RadioConfig, p_tx: np.ndarray, p_rx: np.ndarray, normal: np.ndarray, uni: np.ndarray
    ) -> _PathEffects:
        """Return the effects of ``r.nlos`` regions on paths p_tx -> p_rx (m, 3)."""
        m = len(p_tx)
        z = np.zeros(m)
        if not r.nlos:
            return _PathEffects(np.zeros(m, bool), z, z, z, z, z, z)
        hit = crossings(p_tx, p_rx, r.nlos)
        bias, loss, gap, gsig, gmin, lp = (np.zeros(m) for _ in range(6))
        lo_out, hi_out = r.outlier_range_m
        for j, reg in enumerate(r.nlos):
            h = hit[:, j]
            mu = np.log(max(reg.bias_mean_m, 1e-12)) - reg.bias_log_sigma**2 / 2.0
            lognormal = np.exp(mu + reg.bias_log_sigma * normal) if reg.bias_mean_m > 0 else z
            outlier = (uni[1] < reg.outlier_prob) * (lo_out + (hi_out - lo_out) * uni[2])
            bias += h * (lognormal + outlier)
            loss += h * reg.extra_loss_db
            gap = np.where(h, np.maximum(gap, reg.gap_db), gap)
            gsig = np.where(h, np.maximum(gsig, reg.gap_sigma_db), gsig)
            gmin = np.where(h, np.maximum(gmin, reg.min_gap_db), gmin)
            lp = np.where(h, np.maximum(lp, reg.loss_prob), lp)
        return _PathEffects(np.asarray(hit.any(axis=1)), bias, loss, gap, gsig, gmin, lp)

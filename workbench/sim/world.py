"""The simulated world: run a scenario and return every gateway's clean line stream plus truth.

``simulate(scenario)`` is pure and deterministic for a given scenario (seed
included). Its output is what each node's UART emits, before the serial link
(:mod:`workbench.sim.link`) adds chunking and faults.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from workbench.model.constants import LSEQ_WRAP, TICK_S
from workbench.model.events import RX_EXTRAS, Frame
from workbench.sim.air import Outcome, Stage, resolve
from workbench.sim.channel import Channel, Unit
from workbench.sim.lines import (
    BootGroup,
    HbGroup,
    RxGroup,
    TxGroup,
    boot_payloads,
    finish,
    hb_payloads,
    rx_payloads,
    tx_payloads,
)
from workbench.sim.protocols import BUILDERS, Context
from workbench.sim.scenario import Scenario
from workbench.sim.units import RNG_HOST, RNG_STAGE, build_units, stream, unit_ids

log = logging.getLogger(__name__)
_NS = 1_000_000_000
_PRIO = {"BOOT": 0, "HB": 1, "TX": 2, "RX": 3}


@dataclass(frozen=True, slots=True)
class GatewayLines:
    """One gateway's clean output: host times (n,) int64 ns and the n lines, in order."""

    gateway: str
    port: str
    t_ns: np.ndarray
    lines: list[bytes]


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground-truth tag positions: arrays (n,), host time base without gateway latency."""

    t_ns: np.ndarray
    tag: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray


@dataclass(frozen=True, slots=True)
class World:
    """Everything a simulated session produced, and the hidden state tests may check against."""

    scenario: Scenario
    gateways: dict[str, GatewayLines]
    truth: Truth
    units: list[Unit]
    stages: list[Stage]
    outcome: Outcome

    def unit(self, node: str) -> Unit:
        """Return the radio ``node``."""
        return next(u for u in self.units if u.id == node)

    @property
    def n_lines(self) -> int:
        """Return the number of lines all gateways emitted."""
        return sum(len(g.lines) for g in self.gateways.values())


def port_of(gateway: str) -> str:
    """Return the port label of a simulated gateway."""
    return f"sim://{gateway}"


class _Groups:
    """Lines of one node being assembled: per group its payload builder and row times."""

    def __init__(self) -> None:
        self.items: list[tuple[str, object, np.ndarray, np.ndarray]] = []

    def add(self, kind: str, group: object, t_s: np.ndarray, life: np.ndarray) -> None:
        if len(t_s):
            self.items.append((kind, group, np.asarray(t_s, float), np.asarray(life, np.int64)))


_BUILD = {"BOOT": boot_payloads, "HB": hb_payloads, "TX": tx_payloads, "RX": rx_payloads}


def _emit(node: str, groups: _Groups) -> tuple[np.ndarray, list[bytes]]:
    """Return (report times s, lines) of a node in time order with lseq restarting per boot."""
    if not groups.items:
        return np.zeros(0), []
    t = np.concatenate([it[2] for it in groups.items])
    life = np.concatenate([it[3] for it in groups.items])
    prio = np.concatenate([np.full(len(it[2]), _PRIO[it[0]]) for it in groups.items])
    order = np.lexsort((prio, t))
    life_sorted = life[order]
    first = np.flatnonzero(np.r_[True, np.diff(life_sorted) != 0])
    rank = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
    lseq = np.empty(len(order), dtype=np.int64)
    lseq[order] = rank % LSEQ_WRAP
    out = np.empty(len(order), dtype=object)
    pos = np.empty(len(order), dtype=np.int64)
    pos[order] = np.arange(len(order))
    start = 0
    for kind, group, ts, _ in groups.items:
        rows = slice(start, start + len(ts))
        out[pos[rows]] = finish(_BUILD[kind](node, lseq[rows].tolist(), group))  # type: ignore[operator]
        start += len(ts)
    return t[order], out.tolist()


def _air_groups(
    world_units: list[Unit],
    k: int,
    stages: list[Stage],
    outcome: Outcome,
    delay_s: float,
    groups: _Groups,
) -> None:
    """Add the TX and RX lines unit ``k`` reports, from every stage."""
    ids = np.array([u.id for u in world_units] + ["*"], dtype=object)  # index -1 -> "*"
    for i, st in enumerate(stages):
        seq = outcome.seq[i]
        if st.report_tx:
            sel = np.flatnonzero(outcome.sent[i] & (st.tx_node == k))
            g = TxGroup(st.frame, ids[st.tx_dst[sel]].tolist(), seq[sel], st.tx_stamp[sel])
            groups.add("TX", g, st.tx_t_s[sel] + delay_s, st.tx_life[sel])
        sel = np.flatnonzero(outcome.received[i] & st.rx_report & (st.rx_node == k))
        tx = st.rx_tx[sel]
        extras = tuple(st.rx_extras[name][sel] for name in RX_EXTRAS[st.frame])
        g2 = RxGroup(
            st.frame,
            ids[st.tx_node[tx]].tolist(),
            seq[tx],
            st.rx.ts[sel],
            st.rx.rxp_dbm[sel],
            st.rx.fpp_dbm[sel],
            st.rx.cfo_ppm[sel],
            extras,
        )
        groups.add("RX", g2, st.rx.t_arr_s[sel] + delay_s, st.rx.life[sel])


def _housekeeping(
    scenario: Scenario,
    channel: Channel,
    k: int,
    stages: list[Stage],
    outcome: Outcome,
    groups: _Groups,
) -> None:
    """Add the BOOT line of every power-up and the heartbeats of unit ``k``."""
    unit = channel.units[k]
    clock, p, r = unit.clock, scenario.protocol, scenario.radio
    role = scenario.survey.node(unit.id).role
    boots = np.array([lf.t_boot_s for lf in clock.lives])
    groups.add(
        "BOOT",
        BootGroup(len(boots), p.fw, role.value, r.ant_delay_ticks),
        boots,
        np.arange(len(boots)),
    )
    phase = 0.05 + 0.9 * float(stream(scenario.seed, RNG_HOST, 1000 + k).random()) * p.heartbeat_s
    life, ticks = clock.periodic(p.heartbeat_s, phase, scenario.duration_s)
    t_hb = clock.time_of(ticks, life)
    starts = np.array([lf.start_ticks for lf in clock.lives], dtype=np.int64)
    uptime_ms = np.floor((ticks - starts[life]) * TICK_S * 1000.0).astype(np.int64)
    ok_t, err_t = _reception_times(k, stages, outcome)
    boot_t = boots[life]
    rx_ok = np.searchsorted(ok_t, t_hb) - np.searchsorted(ok_t, boot_t)
    rx_err = np.searchsorted(err_t, t_hb) - np.searchsorted(err_t, boot_t)
    temp = channel.temp_c(k, t_hb)
    groups.add("HB", HbGroup(uptime_ms, temp, rx_ok, rx_err), t_hb, life)


def _reception_times(
    k: int, stages: list[Stage], outcome: Outcome
) -> tuple[np.ndarray, np.ndarray]:
    """Return sorted times of unit ``k``'s good receptions and of frames it heard but lost."""
    ok, err = [], []
    for i, st in enumerate(stages):
        mine = st.rx_node == k
        sent = outcome.sent[i][st.rx_tx]
        ok.append(st.rx.t_arr_s[mine & outcome.received[i]])
        err.append(st.rx.t_arr_s[mine & sent & st.rx.heard & ~outcome.received[i]])
    return np.sort(np.concatenate(ok)), np.sort(np.concatenate(err))


def _host_times(scenario: Scenario, index: int, t_s: np.ndarray) -> np.ndarray:
    """Return monotone host receive times (ns) of lines reported at world times ``t_s``."""
    h = scenario.host
    rng = stream(scenario.seed, RNG_HOST, index)
    latency = h.latency_ms * 1e6 + h.jitter_ms * 1e6 * np.abs(rng.standard_normal(len(t_s)))
    t_ns = h.start_ns + np.rint(t_s * 1e9 + latency).astype(np.int64)
    return np.maximum.accumulate(t_ns) if len(t_ns) else t_ns


def _truth(scenario: Scenario, units: list[Unit], stages: list[Stage], outcome: Outcome) -> Truth:
    """Return truth rows at every RANGE/POLL transmission and on a grid at truth_rate_hz."""
    step = 1.0 / scenario.truth_rate_hz
    grid = np.arange(0.0, scenario.duration_s + 1e-9, step)
    parts: list[tuple[np.ndarray, np.ndarray]] = []
    for spec in scenario.tags:
        k = next(u.index for u in units if u.id == spec.id)
        times = [grid]
        for i, st in enumerate(stages):
            if st.frame in (Frame.RANGE, Frame.POLL):
                times.append(st.tx_t_s[outcome.sent[i] & (st.tx_node == k)])
        t = np.sort(np.concatenate(times))
        parts.append((t, np.full(len(t), spec.id, dtype=object)))
    t = np.concatenate([p[0] for p in parts])
    tag = np.concatenate([p[1] for p in parts])
    pos = np.empty((len(t), 3))
    for spec in scenario.tags:
        sel = tag == spec.id
        pos[sel] = spec.trajectory.positions_m(t[sel])
    t_ns = scenario.host.start_ns + np.rint(t * 1e9).astype(np.int64)
    order = np.argsort(t_ns, kind="stable")
    return Truth(t_ns[order], tag[order], pos[order, 0], pos[order, 1], pos[order, 2])


def simulate(scenario: Scenario) -> World:
    """Return the world a scenario produces: per-gateway clean lines, truth, hidden state."""
    units = build_units(scenario)
    channel = Channel(units, scenario.radio)
    index = {u: i for i, u in enumerate(unit_ids(scenario))}
    ctx = Context(scenario, channel, index, lambda key: stream(scenario.seed, RNG_STAGE, key))
    stages = BUILDERS[scenario.protocol.kind](ctx)
    outcome = resolve(stages, scenario.radio.frame_air_us * 1e-6)
    gateways: dict[str, GatewayLines] = {}
    delay_s = scenario.protocol.report_delay_us * 1e-6
    for gi, node in enumerate(scenario.infrastructure):
        groups = _Groups()
        k = index[node]
        _housekeeping(scenario, channel, k, stages, outcome, groups)
        _air_groups(units, k, stages, outcome, delay_s, groups)
        t_s, lines = _emit(node, groups)
        gateways[node] = GatewayLines(node, port_of(node), _host_times(scenario, gi, t_s), lines)
    log.info(
        "simulated %s: %d lines on %d gateways",
        scenario.source,
        sum(len(g.lines) for g in gateways.values()),
        len(gateways),
    )
    return World(
        scenario, gateways, _truth(scenario, units, stages, outcome), units, stages, outcome
    )

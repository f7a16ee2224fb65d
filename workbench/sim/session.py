"""From a simulated world to what a recorder would have written: link stage, then MCAP.

:func:`deliver_world` passes every gateway's clean lines through the serial
link model (:func:`workbench.sim.link.deliver`), and :func:`write_log` feeds
the resulting chunks, merged across gateways in host-time order, to
:class:`workbench.logformat.LogWriter` exactly as ``uwb-record`` does, plus the
ground truth, the survey and the scenario text.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.logformat.writer import LogWriter
from workbench.sim.link import GatewayStream, LinkConfig, deliver
from workbench.sim.scenario import Scenario, load_scenario
from workbench.sim.units import RNG_LINK, stream
from workbench.sim.world import World, simulate

log = logging.getLogger(__name__)

#: Order of log writes that share one host time: data read before the port went away.
_CHUNK, _DISCONNECT, _RECONNECT = 1, 0, 2


@dataclass(frozen=True, slots=True)
class SessionSummary:
    """What one simulated session wrote."""

    path: Path
    duration_s: float
    gateways: int
    lines: int
    chunks: int
    bytes: int
    truth_rows: int
    file_bytes: int


def deliver_world(world: World) -> dict[str, GatewayStream]:
    """Return every gateway's delivered stream (chunks, disconnects) after the link model."""
    sc = world.scenario
    out = {}
    for gi, (gw, g) in enumerate(world.gateways.items()):
        cfg = LinkConfig.from_dict(sc.link_table(gw))
        out[gw] = deliver(
            g.t_ns, g.lines, cfg, stream(sc.seed, RNG_LINK, gi), start_ns=sc.host.start_ns
        )
    return out


def _write_order(streams: dict[str, GatewayStream]) -> tuple[np.ndarray, ...]:
    """Return (t_ns, what, gateway index, item index) of every write, in host-time order."""
    cols: list[list[np.ndarray]] = [[], [], [], []]
    for gi, s in enumerate(streams.values()):
        n, k = len(s.chunks), len(s.disconnects)
        marks = np.array(s.disconnects, dtype=np.int64).reshape(k, 2)
        cols[0] += [np.fromiter((c[0] for c in s.chunks), np.int64, n), marks[:, 0], marks[:, 1]]
        cols[1] += [np.full(n, _CHUNK), np.full(k, _DISCONNECT), np.full(k, _RECONNECT)]
        cols[2] += [np.full(n + 2 * k, gi)]
        cols[3] += [np.arange(n), np.arange(k), np.arange(k)]
    t, what, gw, item = (np.concatenate(c) if c else np.zeros(0, np.int64) for c in cols)
    order = np.lexsort((gw, what, t))
    return t[order], what[order], gw[order], item[order]


def write_log(path: str | Path, world: World, streams: dict[str, GatewayStream]) -> SessionSummary:
    """Return a summary after writing the session log at ``path`` (overwritten)."""
    sc = world.scenario
    names = list(streams)
    writer = LogWriter(path, survey=sc.survey, source=f"uwb-sim {sc.source}", scenario_toml=sc.text)
    try:
        for gw in names:
            writer.add_gateway(gw, world.gateways[gw].port)
        t, what, gw_idx, item = _write_order(streams)
        for tn, w, gi, j in zip(t.tolist(), what.tolist(), gw_idx.tolist(), item.tolist()):
            gw = names[gi]
            if w == _CHUNK:
                writer.write_raw(gw, tn, streams[gw].chunks[j][1])
            elif w == _DISCONNECT:
                writer.mark_disconnect(gw, tn, "simulated cable pull")
            else:
                writer.mark_reconnect(gw, tn)
        tr = world.truth
        writer.write_truth(tr.t_ns, tr.tag, tr.x_m, tr.y_m, tr.z_m)
    finally:
        writer.close()
    p = Path(path)
    return SessionSummary(
        path=p,
        duration_s=sc.duration_s,
        gateways=len(names),
        lines=world.n_lines,
        chunks=sum(len(s.chunks) for s in streams.values()),
        bytes=sum(s.n_bytes for s in streams.values()),
        truth_rows=len(tr.t_ns),
        file_bytes=p.stat().st_size,
    )


def run(scenario: Scenario | str | Path, out: str | Path) -> SessionSummary:
    """Return the summary of simulating ``scenario`` (object or file) into the log ``out``."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    world = simulate(sc)
    return write_log(out, world, deliver_world(world))

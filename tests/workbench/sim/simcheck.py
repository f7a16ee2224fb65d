"""Test helpers: recover TDoAs and DS-TWR ranges from simulated gateway lines, independently.

These re-implement the paper's two-SYNC clock model and the asymmetric DS-TWR
estimator from RADIO.md directly on parsed lines, so the simulator is checked
against textbook formulas rather than against its own internals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.gateway.codec import parse_line
from workbench.model.constants import C_AIR_M_S, TICK_S, TS_WRAP
from workbench.model.events import Frame, Rx, Tx
from workbench.sim.world import World


def unwrap(ts: np.ndarray) -> np.ndarray:
    """Return 40-bit timestamps (in time order, each step < 17.2 s) unwrapped to int64."""
    ts = np.asarray(ts, dtype=np.int64)
    if len(ts) == 0:
        return ts
    steps = np.diff(ts) % TS_WRAP
    return ts[0] + np.concatenate([[0], np.cumsum(steps)])


def events(world: World, gateway: str) -> list[Rx | Tx]:
    """Return the parsed TX and RX events of one gateway's clean stream, in order."""
    out = []
    for line in world.gateways[gateway].lines:
        ev = parse_line(line)
        assert not hasattr(ev, "reason"), (line, ev)
        if isinstance(ev, (Rx, Tx)):
            out.append(ev)
    return out


@dataclass(frozen=True)
class TdoaEpochs:
    """Per RANGE heard by every anchor: its key and its sync-clock reception time per anchor."""

    keys: list[tuple[str, int, int]]
    t_sync_ticks: np.ndarray  # (n_frames, n_anchors), sync-node ticks
    skew: np.ndarray  # (n_frames, n_anchors), m_k of the two SYNCs used


def two_sync_epochs(world: World, anchors: list[str], sync: str) -> TdoaEpochs:
    """Return, per RANGE, t_hat = t_S,i + zeta_k + (t_T,k - t_S,k,i) / m_k at every anchor.

    m_k = (t_S,k,i - t_S,k,i-1) / (t_S,i - t_S,i-1) from the two SYNCs before the RANGE.
    """
    sync_tx = [e for e in events(world, sync) if isinstance(e, Tx) and e.frame is Frame.SYNC]
    raw = np.array([e.ts for e in sync_tx])
    sync_unwrapped = dict(zip(raw.tolist(), unwrap(raw).tolist()))
    p_sync = np.array(world.scenario.survey.node(sync).position_m)
    per_anchor = []
    for a in anchors:
        evs = [e for e in events(world, a) if isinstance(e, Rx)]
        ts = unwrap(np.array([e.ts for e in evs]))
        zeta = (
            np.linalg.norm(np.array(world.scenario.survey.node(a).position_m) - p_sync) / C_AIR_M_S
        )
        found: dict[tuple[str, int, int], tuple[float, float]] = {}
        prev: tuple[int, int] | None = None
        last: tuple[int, int] | None = None
        for e, t in zip(evs, ts.tolist()):
            if e.frame is Frame.SYNC:
                prev, last = last, (t, sync_unwrapped[e.sync_tx_ts])
            elif e.frame is Frame.RANGE and prev is not None and last is not None:
                m = (last[0] - prev[0]) / (last[1] - prev[1])
                t_hat = last[1] + zeta / TICK_S + (t - last[0]) / m
                found[(e.src, e.seq, last[1])] = (t_hat, m)
        per_anchor.append(found)
    keys = sorted(set.intersection(*(set(f) for f in per_anchor)), key=lambda k: k[2])
    t_hat = np.array([[f[k][0] for f in per_anchor] for k in keys])
    skew = np.array([[f[k][1] for f in per_anchor] for k in keys])
    return TdoaEpochs(keys, t_hat, skew)


def twr_ranges(world: World, anchor: str) -> tuple[np.ndarray, np.ndarray]:
    """Return (host t_ns of RX FINAL, asymmetric DS-TWR range m) of every complete exchange."""
    evs = events(world, anchor)
    t_ns = world.gateways[anchor].t_ns
    line_t = [
        t
        for t, line in zip(t_ns.tolist(), world.gateways[anchor].lines)
        if b",RX," in line or b",TX," in line
    ]
    out_t, out_r = [], []
    poll: Rx | None = None
    resp: Tx | None = None
    for e, t in zip(evs, line_t):
        if isinstance(e, Rx) and e.frame is Frame.POLL:
            poll, resp = e, None
        elif isinstance(e, Tx) and e.frame is Frame.RESP and poll is not None and e.seq == poll.seq:
            resp = e
        elif isinstance(e, Rx) and e.frame is Frame.FINAL and resp is not None and poll is not None:
            if e.seq == poll.seq and e.src == poll.src:
                ra = (e.resp_rx_ts - e.poll_tx_ts) % TS_WRAP
                da = (e.final_tx_ts - e.resp_rx_ts) % TS_WRAP
                rb = (e.ts - resp.ts) % TS_WRAP
                db = (resp.ts - poll.ts) % TS_WRAP
                tof = (ra * rb - da * db) / (ra + rb + da + db)
                out_t.append(t)
                out_r.append(tof * TICK_S * C_AIR_M_S)
            poll, resp = None, None
    return np.array(out_t, dtype=np.int64), np.array(out_r)


PAPER_SURVEY = """
[survey]
version = 1
name = "paper-room"
frame = "room"
dimensions = 2

[[survey.node]]
id = "A1"
role = "anchor"
position_m = [5.2, 4.3, 0.0]

[[survey.node]]
id = "A2"
role = "anchor"
position_m = [0.0, 0.0, 0.0]

[[survey.node]]
id = "A3"
role = "anchor"
position_m = [0.0, 4.3, 0.0]

[[survey.node]]
id = "S0"
role = "sync"
position_m = [2.0, 0.0, 0.0]
"""

ANCHORS = ["A1", "A2", "A3"]
TAG_POS_M = np.array([0.0, 2.0, 0.0])


def paper_text(
    protocol: str,
    radio: str = "ideal = true",
    tags: str | None = None,
    duration_s: float = 20.0,
    seed: int = 7,
    extra: str = "",
) -> str:
    """Return a scenario in the paper's room; ``protocol`` and ``radio`` are table bodies."""
    if tags is None:
        tags = '[[tag]]\nid = "T1"\nposition_m = [0.0, 2.0]\n'
    return (
        f"seed = {seed}\nduration_s = {duration_s}\n{PAPER_SURVEY}\n[protocol]\n{protocol}\n\n"
        f"[radio]\n{radio}\n\n{tags}\n{extra}\n"
    )


def geometric_ddiff_m(world: World, anchors: list[str], tag_pos_m: np.ndarray) -> np.ndarray:
    """Return |p - a_k| - |p - a_0| for k = 1.. (the architecture's ddiff convention)."""
    d = np.linalg.norm(world.scenario.survey.positions(anchors) - tag_pos_m, axis=1)
    return d[1:] - d[0]

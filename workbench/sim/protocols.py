"""The three protocols as stages of candidate frames (see :mod:`workbench.sim.air`).

* ``tdoa-forward`` (the paper): a tag sends REQ to the sync node at its rate;
  the sync node answers with a broadcast SYNC after ``reply_delay_us``; the
  tag, having heard the SYNC, sends RANGE ``range_reply_delay_us`` later.
* ``tdoa-periodic``: the sync node broadcasts SYNC every ``sync_interval_ms`` of
  its own clock; every tag that heard it sends its RANGEs at
  ``range_delay_ms + slot * slot_ms + k / rate_hz`` after it (k < rate x interval).
* ``twr``: each tag runs DS-TWR exchanges at its rate, round robin over the
  anchors: POLL, RESP after ``reply_delay_us`` (anchor clock), FINAL after
  ``reply_delay_us`` (tag clock) carrying the tag's three timestamps.

Every planned transmission time is in the sender's own ticks (delayed TX).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from workbench.model.constants import TICK_S
from workbench.model.events import Frame
from workbench.sim.air import Stage
from workbench.sim.channel import Channel
from workbench.sim.scenario import ProtocolKind, Scenario

#: First SYNC of the periodic protocol, local time after the sync node's boot.
_FIRST_SYNC_S = 0.005
_DEFAULT_RATE_HZ = 10.0


@dataclass(frozen=True, slots=True)
class Context:
    """What a protocol builder needs: the scenario, the channel, unit indices, random streams."""

    scenario: Scenario
    channel: Channel
    index: dict[str, int]
    rng: Callable[[int], np.random.Generator]

    def ids(self, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """Return the unit indices of ``names``."""
        return np.array([self.index[n] for n in names], dtype=np.int64)


def _ticks(seconds: float) -> int:
    return round(seconds / TICK_S)


def _transmit(
    ctx: Context,
    node: np.ndarray,
    planned: np.ndarray,
    life: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (stamp, on-air time, valid) of delayed transmissions by units ``node``."""
    stamp = np.zeros(len(node), dtype=np.int64)
    t = np.zeros(len(node))
    valid = life >= 0
    lf = np.maximum(life, 0)
    for k in np.unique(node).tolist():
        sel = node == k
        stamp[sel], t[sel] = ctx.channel.transmit(k, planned[sel], lf[sel])
        valid[sel] &= ctx.channel.units[k].clock.life_of(t[sel]) == life[sel]
    return stamp, t, valid & (t < ctx.scenario.duration_s)


def _stage(
    ctx: Context,
    key: int,
    frame: Frame,
    node: np.ndarray,
    dst: np.ndarray,
    planned: np.ndarray,
    life: np.ndarray,
    rx_tx: np.ndarray,
    rx_node: np.ndarray,
    rx_report: np.ndarray,
    **kw: object,
) -> Stage:
    """Return a stage: transmit the candidates, then receive them at every listed receiver."""
    stamp, t, valid = _transmit(ctx, node, planned, life)
    rec = ctx.channel.receive(node[rx_tx], t[rx_tx], rx_node, ctx.rng(key))
    return Stage(frame, node, dst, stamp, t, life, valid, rx_tx, rx_node, rec, rx_report, **kw)  # type: ignore[arg-type]


def _schedule(
    ctx: Context, node: int, period_s: float, phase_s: float
) -> tuple[np.ndarray, np.ndarray]:
    clock = ctx.channel.units[node].clock
    return clock.periodic(period_s, phase_s, ctx.scenario.duration_s)


def _tag_schedules(ctx: Context, default_rate: float) -> tuple[np.ndarray, ...]:
    """Return (tag unit, life, planned ticks, index within the tag) of every tag's own schedule."""
    nodes, lives, ticks, nth = [], [], [], []
    slot_s = ctx.scenario.protocol.slot_ms * 1e-3
    for spec in ctx.scenario.tags:
        rate = spec.rate_hz or ctx.scenario.protocol.rate_hz or default_rate
        k = ctx.index[spec.id]
        life, tk = _schedule(ctx, k, 1.0 / rate, 0.01 + spec.slot * slot_s)
        nodes.append(np.full(len(tk), k, dtype=np.int64))
        lives.append(life)
        ticks.append(tk)
        nth.append(np.arange(len(tk)) + spec.slot)
    return tuple(np.concatenate(a) for a in (nodes, lives, ticks, nth))


def _fanout(n_tx: int, receivers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (rx_tx, rx_node) for every transmission heard by every one of ``receivers``."""
    return np.repeat(np.arange(n_tx), len(receivers)), np.tile(receivers, n_tx)


def tdoa_forward(ctx: Context) -> list[Stage]:
    """Return the REQ, SYNC, RANGE stages of the paper's forward TDoA."""
    p = ctx.scenario.protocol
    sync, anchors = ctx.index[p.sync_node or ""], ctx.ids(p.anchors)
    tag, life, planned, _ = _tag_schedules(ctx, _DEFAULT_RATE_HZ)
    e = len(tag)
    one = np.arange(e)
    req = _stage(
        ctx,
        1,
        Frame.REQ,
        tag,
        np.full(e, sync),
        planned,
        life,
        one,
        np.full(e, sync),
        np.ones(e, bool),
    )
    a_tx, a_node = _fanout(e, anchors)
    rx_tx = np.concatenate([a_tx, one])
    sync_stage = _stage(
        ctx,
        2,
        Frame.SYNC,
        np.full(e, sync),
        np.full(e, -1),
        req.rx.ts + _ticks(p.reply_delay_us * 1e-6),
        req.rx.life,
        rx_tx,
        np.concatenate([a_node, tag]),
        np.r_[np.ones(len(a_tx), bool), np.zeros(e, bool)],
        trigger=(0, one),
        report_tx=True,
    )
    sync_stage.rx_extras["sync_tx_ts"] = sync_stage.tx_stamp[rx_tx]
    at_tag = len(a_tx) + one
    rng_stage = _stage(
        ctx,
        3,
        Frame.RANGE,
        tag,
        np.full(e, -1),
        sync_stage.rx.ts[at_tag] + _ticks(p.range_reply_delay_us * 1e-6),
        sync_stage.rx.life[at_tag],
        a_tx,
        a_node,
        np.ones(len(a_tx), bool),
        trigger=(1, at_tag),
    )
    return [req, sync_stage, rng_stage]


def tdoa_periodic(ctx: Context) -> list[Stage]:
    """Return the SYNC and RANGE stages of periodic-SYNC TDoA with tags in slots."""
    p = ctx.scenario.protocol
    sync, anchors = ctx.index[p.sync_node or ""], ctx.ids(p.anchors)
    tags = ctx.ids([t.id for t in ctx.scenario.tags])
    interval_s = p.sync_interval_ms * 1e-3
    life, planned = _schedule(ctx, sync, interval_s, _FIRST_SYNC_S)
    n_sync = len(planned)
    a_tx, a_node = _fanout(n_sync, anchors)
    t_tx, t_node = _fanout(n_sync, tags)
    rx_tx = np.concatenate([a_tx, t_tx])
    sync_stage = _stage(
        ctx,
        1,
        Frame.SYNC,
        np.full(n_sync, sync),
        np.full(n_sync, -1),
        planned,
        life,
        rx_tx,
        np.concatenate([a_node, t_node]),
        np.r_[np.ones(len(a_tx), bool), np.zeros(len(t_tx), bool)],
        report_tx=True,
    )
    sync_stage.rx_extras["sync_tx_ts"] = sync_stage.tx_stamp[rx_tx]
    rows, delays, nodes = [], [], []
    for j, spec in enumerate(ctx.scenario.tags):
        rate = spec.rate_hz or p.rate_hz or 1.0 / interval_s
        n = max(1, round(rate * interval_s))
        d = p.range_delay_ms * 1e-3 + spec.slot * p.slot_ms * 1e-3 + np.arange(n) / rate
        rows.append(np.repeat(len(a_tx) + np.arange(n_sync) * len(tags) + j, n))
        delays.append(np.tile(np.rint(d / TICK_S).astype(np.int64), n_sync))
        nodes.append(np.full(n_sync * n, tags[j]))
    trig, delay, node = (np.concatenate(a) for a in (rows, delays, nodes))
    r_tx, r_node = _fanout(len(trig), anchors)
    rng_stage = _stage(
        ctx,
        2,
        Frame.RANGE,
        node,
        np.full(len(node), -1),
        sync_stage.rx.ts[trig] + delay,
        sync_stage.rx.life[trig],
        r_tx,
        r_node,
        np.ones(len(r_tx), bool),
        trigger=(0, trig),
    )
    return [sync_stage, rng_stage]


def twr(ctx: Context) -> list[Stage]:
    """Return the POLL, RESP, FINAL stages of tag-initiated DS-TWR, round robin over anchors."""
    p = ctx.scenario.protocol
    anchors = ctx.ids(p.anchors)
    tag, life, planned, nth = _tag_schedules(ctx, _DEFAULT_RATE_HZ)
    e = len(tag)
    one = np.arange(e)
    target = anchors[nth % len(anchors)]
    reply = _ticks(p.reply_delay_us * 1e-6)
    poll = _stage(ctx, 1, Frame.POLL, tag, target, planned, life, one, target, np.ones(e, bool))
    resp = _stage(
        ctx,
        2,
        Frame.RESP,
        target,
        tag,
        poll.rx.ts + reply,
        poll.rx.life,
        one,
        tag,
        np.zeros(e, bool),
        trigger=(0, one),
        echo_seq=True,
        report_tx=True,
    )
    final = _stage(
        ctx,
        3,
        Frame.FINAL,
        tag,
        target,
        resp.rx.ts + reply,
        resp.rx.life,
        one,
        target,
        np.ones(e, bool),
        trigger=(1, one),
        echo_seq=True,
    )
    final.rx_extras.update(
        poll_tx_ts=poll.tx_stamp, resp_rx_ts=resp.rx.ts, final_tx_ts=final.tx_stamp
    )
    return [poll, resp, final]


BUILDERS: dict[ProtocolKind, Callable[[Context], list[Stage]]] = {
    ProtocolKind.TDOA_FORWARD: tdoa_forward,
    ProtocolKind.TDOA_PERIODIC: tdoa_periodic,
    ProtocolKind.TWR: twr,
}

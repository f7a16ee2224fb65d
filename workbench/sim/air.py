"""Frames on the air: stages of a protocol, their causal triggers, collisions, sequence numbers.

A protocol is a list of :class:`Stage` s. A stage is one frame type sent by
many (node, time) candidates and received by many receivers. A candidate of a
triggered stage is sent only when the reception that triggers it succeeded
(a SYNC answers a received REQ, a RANGE answers a received SYNC...). Every
time and timestamp of every candidate is computed once; :func:`resolve` then
only decides which candidates happen.

Collisions: two sent frames whose on-air times are closer than the frame
duration destroy each other at every receiver (no capture effect; a node that
transmits cannot receive either). Losing a frame can cancel frames that it
triggered, which can remove other collisions, so :func:`resolve` iterates to a
fixed point; collision marks only accumulate, so it terminates, and a frame
once marked stays lost even if the frame it overlapped is later cancelled (a
conservative, always self-consistent outcome).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.model.constants import SEQ_WRAP
from workbench.model.events import Frame
from workbench.sim.channel import Reception


@dataclass(frozen=True, slots=True)
class Stage:
    """Candidates of one frame type and their receptions (arrays per row).

    ``tx_*`` arrays have shape (m,), ``rx_*`` arrays shape (r,) with ``rx_tx``
    indexing the transmission each reception is of. ``trigger`` is (index of an
    earlier stage, (m,) reception rows of that stage) or None for frames sent
    unconditionally. ``echo_seq`` makes the frame carry the sequence number of
    the transmission that triggered it (RESP, FINAL) instead of a new one.
    """

    frame: Frame
    tx_node: np.ndarray
    tx_dst: np.ndarray
    tx_stamp: np.ndarray
    tx_t_s: np.ndarray
    tx_life: np.ndarray
    tx_valid: np.ndarray
    rx_tx: np.ndarray
    rx_node: np.ndarray
    rx: Reception
    rx_report: np.ndarray
    trigger: tuple[int, np.ndarray] | None = None
    echo_seq: bool = False
    report_tx: bool = False
    rx_extras: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Outcome:
    """What happened: per stage, sent (m,), collided (m,), received (r,) and seq (m,)."""

    sent: list[np.ndarray]
    collided: list[np.ndarray]
    received: list[np.ndarray]
    seq: list[np.ndarray]


def _collisions(times: list[np.ndarray], sent: list[np.ndarray], air_s: float) -> list[np.ndarray]:
    """Return per stage which sent frames overlap another sent frame on the air."""
    sizes = [len(t) for t in times]
    t = np.concatenate(times)
    s = np.concatenate(sent)
    flag = np.zeros(len(t), dtype=bool)
    idx = np.flatnonzero(s)
    if len(idx) > 1 and air_s > 0:
        order = idx[np.argsort(t[idx], kind="stable")]
        close = np.diff(t[order]) < air_s
        flag[order[1:][close]] = True
        flag[order[:-1][close]] = True
    return np.split(flag, np.cumsum(sizes)[:-1])


def _pass(
    stages: list[Stage], collided: list[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    sent: list[np.ndarray] = []
    received: list[np.ndarray] = []
    for st, coll in zip(stages, collided):
        snt = st.tx_valid.copy()
        if st.trigger is not None:
            k, rows = st.trigger
            snt &= received[k][rows]
        sent.append(snt)
        received.append(snt[st.rx_tx] & ~coll[st.rx_tx] & st.rx.ok)
    return sent, received


def resolve(stages: list[Stage], air_s: float, max_rounds: int = 50) -> Outcome:
    """Return which candidates are sent and received, with collisions, and their seq numbers."""
    collided = [np.zeros(len(st.tx_t_s), dtype=bool) for st in stages]
    for _ in range(max_rounds):
        sent, received = _pass(stages, collided)
        new = _collisions([st.tx_t_s for st in stages], sent, air_s)
        new = [a | b for a, b in zip(new, collided)]
        if all(np.array_equal(a, b) for a, b in zip(new, collided)):
            break
        collided = new
    return Outcome(sent, collided, received, _sequence_numbers(stages, sent))


def _sequence_numbers(stages: list[Stage], sent: list[np.ndarray]) -> list[np.ndarray]:
    """Return per stage the over-the-air seq of each candidate (valid where sent).

    Every node counts the frames it originates in on-air order, 0, 1, ... mod
    256, restarting at each boot; an ``echo_seq`` frame repeats the seq of the
    frame its trigger received.
    """
    own = [i for i, st in enumerate(stages) if not st.echo_seq]
    node = np.concatenate([stages[i].tx_node[sent[i]] for i in own])
    life = np.concatenate([stages[i].tx_life[sent[i]] for i in own])
    t = np.concatenate([stages[i].tx_t_s[sent[i]] for i in own])
    order = np.lexsort((t, life, node))
    rank = np.empty(len(order), dtype=np.int64)
    key = node[order] * 1_000_003 + life[order]
    starts = np.flatnonzero(np.r_[True, np.diff(key) != 0])
    counts = np.diff(np.r_[starts, len(order)])
    rank[order] = np.arange(len(order)) - np.repeat(starts, counts)
    seq: list[np.ndarray] = [np.zeros(len(st.tx_t_s), dtype=np.int64) for st in stages]
    pos = 0
    for i in own:
        n = int(sent[i].sum())
        seq[i][sent[i]] = rank[pos : pos + n] % SEQ_WRAP
        pos += n
    for i, st in enumerate(stages):
        if st.echo_seq and st.trigger is not None:
            k, rows = st.trigger
            seq[i] = seq[k][stages[k].rx_tx[rows]]
    return seq

"""Random gateway events of every kind and frame, for the codec, ingest and log-format tests."""

from __future__ import annotations

import numpy as np

from workbench.model.events import Event, Frame, Heartbeat, Rx, Tx


def random_events(rng: np.random.Generator, node: str, n: int, lseq0: int = 0) -> list[Event]:
    """Return n events of every kind and frame from ``node``, lseq counting up from lseq0."""
    out: list[Event] = []
    for i in range(n):
        lseq = (lseq0 + i) % 65536
        ts = int(rng.integers(0, 2**40))
        pick = int(rng.integers(0, 10))
        power = None if rng.random() < 0.1 else round(float(rng.uniform(-95, -60)), 1)
        cfo = None if rng.random() < 0.3 else round(float(rng.normal(0, 8)), 3)
        if pick == 0:
            out.append(Heartbeat(node, lseq, int(rng.integers(0, 10**7)),
                                 None if rng.random() < 0.2 else 31.5, 5123, None))
        elif pick == 1:
            out.append(Tx(node, lseq, Frame.SYNC, "*", int(rng.integers(0, 256)), ts))
        elif pick == 2:
            out.append(Tx(node, lseq, Frame.RESP, "T1", int(rng.integers(0, 256)), ts))
        else:
            frame = [Frame.SYNC, Frame.RANGE, Frame.REQ, Frame.POLL, Frame.FINAL,
                     Frame.RANGE, Frame.SYNC][pick - 3]
            extras: dict[str, int | None] = {}
            if frame is Frame.SYNC:
                extras["sync_tx_ts"] = int(rng.integers(0, 2**40))
            if frame is Frame.FINAL:
                extras.update(poll_tx_ts=ts ^ 1, resp_rx_ts=None, final_tx_ts=ts ^ 7)
            out.append(Rx(node, lseq, frame, "T2", int(rng.integers(0, 256)), ts, power,
                          None if power is None else power - 1.2, cfo, **extras))
    return out

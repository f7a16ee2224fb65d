"""Where a live fix's time goes: per fix, the host time of each step from its frame's first
report to its publication.

Every time is ``time.time_ns()`` (one clock for the recorder and the live process). A
frame's reports come in several reads (one per gateway); the one that bounds the fix is the
last report read. Its batch carries the recorder's stamps (handed to the live queue, sent
down the pipe), the live process stamps its arrival in the feed and the window that took
it, and the pipeline the run that handed the frame out, the fix and its publication. The
stages below add up to the fix's latency (first report -> published) exactly:

============  ===============================================================================
spread        first report read -> last report read (the frame's reads of the gateways)
writer        last report read -> the writer thread hands its parsed batch on (queue, parse)
sender        handed on -> sent down the pipe (the sender thread)
pipe          sent -> received by the live process
busy          received -> the end of the pipeline's run in progress then (0 if it was idle)
feed          -> taken in a window (the other gateways' reads: the watermark; the wake-up)
wait          taken -> start of the run that hands the frame out (not complete before)
epochs        that run's start -> the frame handed out (epoch assembly)
solve         handed out -> fix (clock, measurements, solve)
publish       fix -> offered to the outputs (estimates, encoding, queueing)
============  ===============================================================================

Docs: docs/recording.md, "Live".
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from workbench.epochs.tables import Columns

#: The stages, in order (see the module doc).
STAGES = ("spread", "writer", "sender", "pipe", "busy", "feed", "wait", "epochs", "solve",
          "publish")
#: The per-row stamps a batch may carry from the recorder (ns), in the order taken.
STAMPS = ("put_ns", "sent_ns", "recv_ns")
#: A frame's last report is forgotten this long after it was read, if no fix came of it.
_KEEP_NS = 5_000_000_000


class FixStages:
    """Per fix, ns in each stage (:data:`STAGES`); fed by the live feed and pipeline."""

    def __init__(self) -> None:
        # (tag, seq) -> (last report read, put, sent, received, run in progress until, taken)
        self._last: dict[tuple[str, int], tuple[int, ...]] = {}
        self._rows: list[tuple[int, ...]] = []
        self._pruned_ns = 0

    def note_window(self, rx: pd.DataFrame | Columns, stamps: Mapping[str, np.ndarray],
                    taken_ns: int, idle_ns: int) -> None:
        """Take a window's RX rows and their stamps (:data:`STAMPS`, (n,) ns each; absent:
        the read time) as the feed handed them on at ``taken_ns``; the pipeline's previous
        run ended at ``idle_ns``."""
        if not len(rx):
            return
        table = Columns.of(rx)
        rows = np.flatnonzero(table.codes_of("frame", ["RANGE"]) == 0)
        if not len(rows):
            return
        t = table["t_ns"][rows]
        cols = [stamps[k][rows] if k in stamps else t for k in STAMPS]
        codes, names = table.categories("src")
        tags = np.array([*names, "nan"], dtype=object)[codes[rows]]
        last = self._last
        for tag, seq, *times in zip(tags.tolist(), table["seq"][rows].tolist(), t.tolist(),
                                    *(c.tolist() for c in cols)):
            key = (tag, seq)
            old = last.get(key)
            if old is None or times[0] >= old[0]:
                busy = min(max(idle_ns, times[3]), taken_ns)
                last[key] = (*times, busy, taken_ns)
        if taken_ns - self._pruned_ns > _KEEP_NS:
            self._prune(taken_ns)

    def _prune(self, now_ns: int) -> None:
        self._last = {k: v for k, v in self._last.items() if now_ns - v[0] < _KEEP_NS}
        self._pruned_ns = now_ns

    def note_fixes(self, est: pd.DataFrame, run_ns: int, handed_ns: int, fix_ns: int,
                   published_ns: int) -> None:
        """Take fixes (rows of an estimates table) of a run started at ``run_ns`` that
        handed their frames out at ``handed_ns``, solved them by ``fix_ns`` and offered
        them to the outputs at ``published_ns``."""
        for tag, seq, first in zip(est["tag"].astype(str).tolist(),
                                   est["seq"].to_numpy().tolist(), est["t_ns"].to_numpy().tolist()):
            got = self._last.pop((tag, seq), None)
            if got is None:
                continue
            read, put, sent, recv, busy, taken = got
            self._rows.append((read - first, put - read, sent - put, recv - sent, busy - recv,
                               taken - busy, run_ns - taken, handed_ns - run_ns, fix_ns - handed_ns,
                               published_ns - fix_ns))

    def ms(self) -> dict[str, np.ndarray]:
        """Return each stage's time per fix traced so far, ms (:data:`STAGES` order)."""
        a = np.array(self._rows, dtype=np.int64).reshape(-1, len(STAGES)) * 1e-6
        return {name: a[:, i] for i, name in enumerate(STAGES)}


def stages_line(stages: Mapping[str, np.ndarray]) -> str:
    """Return the stages' p50 / p99 per fix as one summary line ('' with no fix traced)."""
    if not stages or not len(next(iter(stages.values()))):
        return ""
    total = np.sum(list(stages.values()), axis=0)
    after = total - stages["spread"]
    parts = [f"{k} {np.percentile(v, 50):.1f}/{np.percentile(v, 99):.1f}"
             for k, v in stages.items()]
    return (f"live stages, ms p50/p99 of {len(total)} fixes: " + ", ".join(parts)
            + f"; last report -> published {np.percentile(after, 50):.1f}/"
            f"{np.percentile(after, 99):.1f}, max {after.max():.1f}")
